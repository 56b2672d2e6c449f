"""The report of the model-building job: a JSON-ready dict and its markdown rendering.

``report.json`` holds the summary (counts and seconds), the checked configuration, the model
(file, size, fingerprint), the metrics and every scan's record; ``report.md`` shows the same as
tables: one row per scan (status, nearest-point and landmark error, seconds, note) and one per
component (compactness, generalisation, specificity).
"""

from __future__ import annotations

import time
from typing import Any

from torchcranio.pipeline.config import BuildConfig

__all__ = ["REPORT_JSON", "REPORT_MD", "build_report", "report_markdown"]

REPORT_JSON = "report.json"
REPORT_MD = "report.md"


def build_report(
    cfg: BuildConfig,
    items: list[dict[str, Any]],
    model_info: dict[str, Any],
    metrics: dict[str, Any] | None,
    start: float,
) -> dict[str, Any]:
    """The report of a run: summary, configuration, model, metrics and each scan's record.

    Args:
        cfg: the checked configuration.
        items: one record per scan, in input order.
        model_info: the model section (``file``, sizes, fingerprint; ``submodels`` moves to
            the report's top level).
        metrics: the model-quality curves, or None.
        start: :func:`time.perf_counter` at the start of the run.

    Returns:
        The report as a JSON-ready dict.
    """
    kinds = ("done", "resumed", "failed", "rejected", "cancelled")
    counts = {k: sum(r["status"] == k for r in items) for k in kinds}
    model_info = dict(model_info)
    submodels = model_info.pop("submodels", None)
    report = {
        "summary": {"n_scans": len(items), **counts, "seconds": time.perf_counter() - start},
        "config": cfg.summary(),
        "model": model_info,
        "metrics": metrics,
        "items": items,
    }
    if submodels is not None:
        report["submodels"] = submodels
    return report


def report_markdown(report: dict[str, Any]) -> str:
    """The report as markdown: a summary, the scans table and the model-quality tables."""
    lines = ["# Model-building report", ""]
    s = report["summary"]
    lines += [
        f"- scans: {s['n_scans']} (done {s['done']}, resumed {s['resumed']}, failed "
        f"{s['failed']}, rejected by QC {s['rejected']})",
        f"- registration: {report['config']['registration']['method']}",
        f"- model: {report['model']['file'] or 'not built'}",
    ]
    second = report.get("second_pass")
    if second:
        lines.insert(-1, (
            "- second pass: each scan from a model of the other "
            f"{second['first_pass_accepted'] - 1} scans' first pass, "
            f"{second['first_pass_kept']} scan(s) kept their first-pass result"
        ) if second["run"] else f"- second pass: not run ({second['reason']})")  # fmt: skip
    m = report["model"]
    if m.get("n_components"):
        lines.append(
            f"- components: {m['n_components']}, vertices: {m['n_vertices']}, weighted: "
            f"{m['weighted']}"
        )
    lines += [
        "",
        "## Scans",
        "",
        "| scan | status | NPE mean (mm) | landmark error (mm) | time (s) | note |",
        "|---|---|---|---|---|---|",
    ]
    for r in report["items"]:
        npe = r["qc"].get("nearest_point_error")
        lme = r["qc"].get("landmark_error")
        note = (r.get("error") or "").replace("|", "/").replace("\n", " ")[:160]
        lines.append(
            f"| {r['name']} | {r['status']} | {'' if npe is None else f'{npe:.3f}'} | "
            f"{'' if lme is None else f'{lme:.3f}'} | {r['seconds']:.2f} | {note} |"
        )
    q = report.get("metrics") or {}
    if q.get("compactness"):
        lines += _quality_table(
            "Model quality", q, ("generalisation_mm", "specificity_mm"), "(mm)", 3
        )
    t = q.get("texture") or {}
    if t.get("compactness"):
        lines += _quality_table(
            "Texture model quality (RGB in [0, 1])", t, ("generalisation", "specificity"), "", 4
        )
    if report.get("submodels"):
        from torchcranio.pipeline.submodels import submodels_markdown

        lines += submodels_markdown(report["submodels"])
    return "\n".join(lines) + "\n"


def _quality_table(
    title: str, curves: dict[str, Any], keys: tuple[str, str], unit: str, digits: int
) -> list[str]:
    """One row per component: compactness and the two error curves (shorter curves end early)."""
    u = f" {unit}" if unit else ""
    head = f"| m | compactness | generalisation{u} | specificity{u} |"
    lines = ["", f"## {title}", "", head, "|---|---|---|---|"]
    gen, spec = (curves.get(k) or [] for k in keys)
    for i, c in enumerate(curves["compactness"]):
        gv = f"{gen[i]:.{digits}f}" if i < len(gen) else ""
        sv = f"{spec[i]:.{digits}f}" if i < len(spec) else ""
        lines.append(f"| {i + 1} | {c:.4f} | {gv} | {sv} |")
    return lines
