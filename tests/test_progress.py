"""Progress bars: shown on a terminal or when asked, never with ``progress=False``."""

from __future__ import annotations

import io

import torch

from torchcranio._progress import progress_bar, show_progress
from torchcranio.fitting import fit_dense


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_default_follows_the_terminal(monkeypatch):
    monkeypatch.setattr("sys.stderr", io.StringIO())
    assert not show_progress(None)
    monkeypatch.setattr("sys.stderr", _Terminal())
    assert show_progress(None)
    assert not show_progress(False)
    assert show_progress(True)
    bar = progress_bar(3, "work", "step", False)
    bar.update()
    bar.close()


def test_fit_dense_bar_and_same_result(capsys):
    from tests.fitting.conftest import random_model

    model = random_model(n=120, k=4)
    g = torch.Generator().manual_seed(11)
    scans = [model(torch.randn(1, 4, generator=g, dtype=model.dtype))[0] for _ in range(2)]
    quiet = fit_dense(model, scans, n_iter=4, progress=False)
    assert capsys.readouterr().err == ""
    shown = fit_dense(model, scans, n_iter=4, progress=True)
    err = capsys.readouterr().err
    assert "fit_dense" in err and "iter" in err
    torch.testing.assert_close(shown.vertices, quiet.vertices, atol=0, rtol=0)


def test_batched_register_shows_one_step_per_scan(capsys, monkeypatch):
    import importlib
    import time
    import types

    # The module (the package binds the name ``register`` to the function).
    reg = importlib.import_module("torchcranio.registration.register")
    from torchcranio.synthetic import head_template
    from torchcranio.synthetic.scan import scan

    tpl = head_template(8)
    sc = scan(tpl.vertices * 1.03, seed=4, template=tpl)
    # The bar is about the loop over scans; each scan's registration is tested elsewhere.
    calls = []

    def one(tpl, sc, *args):
        calls.append(sc)
        # Longer than tqdm's 0.1 s refresh interval, so every step is drawn whatever the load.
        time.sleep(0.15)
        return types.SimpleNamespace(qc={})

    monkeypatch.setattr(reg, "_register_one", one)
    reg.register(tpl, [sc, sc, sc], method="cpd_lb", progress=False)
    assert capsys.readouterr().err == ""
    reg.register(tpl, [sc, sc, sc], method="cpd_lb", progress=True)
    err = capsys.readouterr().err
    assert "register" in err and "scan" in err and "3/3" in err
    assert len(calls) == 6
    # One scan is not a batch: no bar.
    reg.register(tpl, sc, method="cpd_lb", progress=True)
    assert capsys.readouterr().err == ""
