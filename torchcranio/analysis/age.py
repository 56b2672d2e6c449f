"""Age regression: model coefficients as a function of age (and sex), and its inverse (§4.8.1).

The thesis regresses the shape parameters on age by multiple linear regression (Matlab's
``regress``) and decodes the fitted parameters at any age (Fig. 4.28). :class:`AgeRegression` fits
``b(age, sex) = B(age, sex) β`` by least squares for all K coefficients at once, on one of two
documented bases:

- ``"linear"``: ``[1, age]`` (plus a ``sex`` column when sexes are given): the thesis' model;
- ``"spline"``: a natural cubic spline (ESL §5.2.1, eq. 5.4–5.5: cubic between knots, linear
  beyond the boundary knots) with knots at quantiles of the training ages, and, when sexes are
  given, a second spline for the male–female difference. The spline runs in age or in
  ``log(1 + age)`` (growth is fast in infancy and slow later, which the log scale evens out);
  the scale and the number of knots are chosen by k-fold cross-validation of the prediction
  error of the shapes.

Coding of sex: 1 male, 0 female (``"M"``/``"F"`` strings are read too); ``predict(age)`` without
a sex gives the curve at the training set's proportion of men. The inverse,
:meth:`AgeRegression.estimate_age`, finds the age whose predicted coefficients lie closest to a
shape's in the metric of the regression's residual variances; :func:`age_cross_validation`
measures its error on held-out shapes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from torchcranio.analysis.distance import as_linear_model, coefficients
from torchcranio.errors import DegenerateInputError, ParameterError, ShapeError

__all__ = [
    "BASES",
    "AgeRegression",
    "AgeCrossValidation",
    "age_cross_validation",
    "natural_spline_basis",
    "growth_sequence",
    "GROWTH_SEQUENCE_AGES",
]

BASES = ("linear", "spline")
AGE_SCALES = ("linear", "log")
KNOT_CHOICES = (3, 4, 5, 6, 7, 8)
GROWTH_SEQUENCE_AGES = (2.0, 5.0, 10.0, 15.0, 20.0, 40.0, 60.0, 80.0)


def natural_spline_basis(x: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """(n, K) natural cubic spline basis at ``x`` for K ≥ 2 increasing knots (ESL eq. 5.4–5.5).

    Columns: 1, x, then ``d_k(x) − d_{K−1}(x)`` for k = 1..K−2, with
    ``d_k(x) = ((x − ξ_k)₊³ − (x − ξ_K)₊³) / (ξ_K − ξ_k)``. The functions are cubic between
    knots and linear outside the boundary knots.
    """
    x = np.asarray(x, float).reshape(-1)
    xi = np.asarray(knots, float)
    k = len(xi)
    cols = [np.ones_like(x), x]

    def d(j: int) -> np.ndarray:
        return (np.maximum(x - xi[j], 0) ** 3 - np.maximum(x - xi[-1], 0) ** 3) / (xi[-1] - xi[j])

    last = d(k - 2)
    cols += [d(j) - last for j in range(k - 2)]
    return np.stack(cols, axis=1)


def _sex_codes(sex: Any, n: int, name: str = "sex") -> np.ndarray | None:
    if sex is None:
        return None
    arr = np.asarray(sex if not isinstance(sex, torch.Tensor) else sex.cpu().numpy())
    arr = arr.reshape(-1) if arr.ndim else np.full(n, arr.item())
    if arr.dtype.kind in "US":
        table = {"m": 1.0, "male": 1.0, "f": 0.0, "female": 0.0, "1": 1.0, "0": 0.0}
        try:
            arr = np.array([table[str(s).strip().lower()] for s in arr])
        except KeyError as exc:
            raise ParameterError(
                f"{name}: expected M/F or 1/0 values, got {exc.args[0]!r}"
            ) from exc
    arr = arr.astype(float)
    if arr.shape != (n,):
        raise ShapeError(f"{name}: expected {n} values, got {arr.shape[0]}")
    if not np.isin(arr, (0.0, 1.0)).all():
        raise ParameterError(f"{name}: expected 1 (male) or 0 (female) values")
    return arr


def _ages(age: Any, name: str = "ages") -> np.ndarray:
    a = np.asarray(age.cpu().numpy() if isinstance(age, torch.Tensor) else age, float)
    a = a.reshape(-1)
    if not np.isfinite(a).all() or (a < 0).any():
        raise ParameterError(f"{name}: expected finite ages >= 0 (years)")
    return a


@dataclass
class _Fit:
    beta: np.ndarray  # (P, K)
    knots: np.ndarray | None  # years
    residual_var: np.ndarray  # (K,)
    scale: str = "linear"


def _scaled(a: np.ndarray, scale: str) -> np.ndarray:
    return np.log1p(a) if scale == "log" else a


class AgeRegression:
    """Model coefficients against age (and sex) by least squares (thesis §4.8.1).

    Args:
        model: the LinearModel whose coefficients are regressed (used to project vertex sets and
            to decode :meth:`heads`).
        basis: "linear" (the thesis: ``[1, age]``) or "spline" (natural cubic spline).
        n_knots: knots of the spline (≥ 3); None chooses among ``knot_choices`` by cross-validation.
        knot_choices: candidate knot counts for the cross-validation.
        folds: folds of that cross-validation.
        age_scale: the spline's axis: "linear" (age), "log" (``log(1 + age)``) or None to
            choose by cross-validation.

    After :meth:`fit`: ``n_knots_`` and ``age_scale_`` (the choices), ``knots_`` (years),
    ``cv_errors_`` ((scale, knot count) → mean squared prediction error of the shapes, mm²
    summed over the vertices), ``residual_var_`` (K,) and ``age_range_`` (the training ages'
    minimum and maximum).

    Example:
        >>> reg = AgeRegression(model, basis="spline").fit(coeffs, ages, sex)   # doctest: +SKIP
        >>> head = model(reg.predict(5.0, sex=1))                                # doctest: +SKIP
    """

    def __init__(
        self,
        model: Any,
        basis: str = "linear",
        n_knots: int | None = None,
        knot_choices: Sequence[int] = KNOT_CHOICES,
        folds: int = 5,
        age_scale: str | None = None,
    ) -> None:
        if basis not in BASES:
            raise ParameterError(f"basis: expected one of {BASES}, got {basis!r}")
        if n_knots is not None and (not isinstance(n_knots, int) or n_knots < 3):
            raise ParameterError(f"n_knots: expected an integer >= 3 or None, got {n_knots!r}")
        choices = tuple(int(c) for c in knot_choices)
        if not choices or min(choices) < 3:
            raise ParameterError(f"knot_choices: expected counts >= 3, got {knot_choices!r}")
        if not isinstance(folds, int) or folds < 2:
            raise ParameterError(f"folds: expected an integer >= 2, got {folds!r}")
        if age_scale is not None and age_scale not in AGE_SCALES:
            raise ParameterError(
                f"age_scale: expected one of {AGE_SCALES} or None, got {age_scale!r}"
            )
        self.model = model
        self.basis = basis
        self.n_knots = n_knots
        self.knot_choices = choices
        self.folds = folds
        self.age_scale = age_scale
        self._fit: _Fit | None = None
        self.with_sex = False
        self.male_fraction_ = 0.5
        self.n_knots_: int | None = None
        self.age_scale_: str = "linear"
        self.cv_errors_: dict[tuple[str, int], float] = {}
        self.age_range_: tuple[float, float] = (0.0, 0.0)

    # -- design --------------------------------------------------------------------------------
    def _design(
        self, a: np.ndarray, s: np.ndarray | None, knots: np.ndarray | None, scale: str
    ) -> np.ndarray:
        if self.basis == "linear":
            cols = [np.ones_like(a), a]
            if self.with_sex:
                cols.append(s)
            return np.stack(cols, axis=1)
        base = natural_spline_basis(_scaled(a, scale), _scaled(knots, scale))
        if not self.with_sex:
            return base
        return np.concatenate([base, base * s[:, None]], axis=1)

    def _solve(self, a, s, b, knots, scale: str = "linear") -> _Fit:
        x = self._design(a, s, knots, scale)
        beta, *_ = np.linalg.lstsq(x, b, rcond=None)
        resid = b - x @ beta
        dof = max(len(a) - x.shape[1], 1)
        return _Fit(beta, knots, (resid**2).sum(0) / dof, scale)

    def _predict(self, fit: _Fit, a: np.ndarray, s: np.ndarray | None) -> np.ndarray:
        return self._design(a, s, fit.knots, fit.scale) @ fit.beta

    @staticmethod
    def _knots(a: np.ndarray, n: int) -> np.ndarray:
        knots = np.quantile(a, np.linspace(0.0, 1.0, n))
        if len(np.unique(np.round(knots, 9))) < n:
            raise DegenerateInputError(f"ages: too few distinct ages for {n} spline knots")
        return knots

    def _cv_error(self, a, s, b, n_knots: int, scale: str, weight: np.ndarray) -> float:
        rng = np.random.default_rng(0)
        order = rng.permutation(len(a))
        err, count = 0.0, 0
        for fold in np.array_split(order, self.folds):
            train = np.setdiff1d(order, fold)
            try:
                knots = self._knots(a[train], n_knots)
            except DegenerateInputError:
                return math.inf
            fit = self._solve(a[train], None if s is None else s[train], b[train], knots, scale)
            pred = self._predict(fit, a[fold], None if s is None else s[fold])
            err += float((((b[fold] - pred) ** 2) * weight).sum())
            count += fold.size
        return err / count

    # -- fitting -------------------------------------------------------------------------------
    def fit(self, coeffs: Any, ages: Any, sex: Any = None) -> AgeRegression:
        """Fit the regression.

        Args:
            coeffs: (S, K) model coefficients in SD units, or (S, N, 3) vertex sets in
                correspondence with the model (aligned to its mean and projected).
            ages: (S,) years.
            sex: optional (S,) 1 male / 0 female (or "M"/"F").

        Returns:
            ``self``.
        """
        c, _ = coefficients(self.model, coeffs)
        b = c.detach().double().cpu().numpy()
        a = _ages(ages)
        if a.shape[0] != b.shape[0]:
            raise ShapeError(f"ages: expected {b.shape[0]} ages (one per shape), got {a.shape[0]}")
        s = _sex_codes(sex, len(a))
        self.with_sex = s is not None
        if s is not None:
            if s.min() == s.max():
                raise DegenerateInputError("sex: every training shape has the same sex")
            self.male_fraction_ = float(s.mean())
        need = 3 if self.basis == "linear" else 2 * min(self.knot_choices)
        if len(a) < need + 1:
            raise DegenerateInputError(f"coeffs: {len(a)} shapes are too few for this basis")
        knots = None
        scale = "linear"
        if self.basis == "spline":
            limit = len(a) * (self.folds - 1) // self.folds
            counts = self.knot_choices if self.n_knots is None else (self.n_knots,)
            cands = [k for k in counts if k * (2 if s is not None else 1) < limit]
            scales = AGE_SCALES if self.age_scale is None else (self.age_scale,)
            if not cands:
                raise DegenerateInputError(f"coeffs: {len(a)} shapes are too few for splines")
            if len(cands) * len(scales) > 1:
                # Errors in shape space (coefficient errors weighted by the model's variances,
                # mm² summed over the vertices): the components that carry age dominate, not
                # the many that are noise with respect to age.
                lin = as_linear_model(self.model)
                var = lin.stddev.detach().double().cpu().numpy()[: b.shape[1]] ** 2
                self.cv_errors_ = {
                    (sc, k): self._cv_error(a, s, b, k, sc, var) for sc in scales for k in cands
                }
                scale, self.n_knots_ = min(self.cv_errors_, key=self.cv_errors_.get)
            else:
                scale, self.n_knots_ = scales[0], cands[0]
            knots = self._knots(a, self.n_knots_)
        self.age_scale_ = scale
        self._fit = self._solve(a, s, b, knots, scale)
        self.age_range_ = (float(a.min()), float(a.max()))
        return self

    def _require_fit(self) -> _Fit:
        if self._fit is None:
            raise ParameterError("AgeRegression: call fit() first")
        return self._fit

    @property
    def knots_(self) -> np.ndarray | None:
        """Knot positions of the fitted spline (years); None for the linear basis."""
        return self._require_fit().knots

    @property
    def residual_var_(self) -> np.ndarray:
        """(K,) residual variance of each coefficient after the regression."""
        return self._require_fit().residual_var

    @property
    def n_coefficients(self) -> int:
        """Number of regression coefficients per shape coefficient."""
        return int(self._require_fit().beta.shape[1])

    # -- prediction ----------------------------------------------------------------------------
    def _sex_for(self, sex: Any, n: int) -> np.ndarray | None:
        if not self.with_sex:
            return None
        if sex is None:
            return np.full(n, self.male_fraction_)
        return _sex_codes(sex, n)

    def predict(self, age: Any, sex: Any = None) -> torch.Tensor:
        """Coefficients (SD units) at an age: (K,) for a scalar age, (n, K) for (n,) ages.

        ``sex`` (1 male, 0 female) is used when the regression was fitted with sexes; None gives
        the curve at the training set's proportion of men.
        """
        fit = self._require_fit()
        scalar = np.ndim(age.cpu().numpy() if isinstance(age, torch.Tensor) else age) == 0
        a = _ages(age, "age")
        s = self._sex_for(sex, len(a))
        out = self._predict(fit, a, s)
        lin = as_linear_model(self.model)
        t = torch.from_numpy(out).to(dtype=lin.dtype, device=lin.device)
        return t[0] if scalar else t

    def heads(self, age: Any, sex: Any = None) -> torch.Tensor:
        """Vertex sets (n, N, 3) / (N, 3) of the model at the predicted coefficients, mm."""
        lin = as_linear_model(self.model)
        with torch.no_grad():
            return lin(self.predict(age, sex))

    def estimate_age(self, shapes: Any, sex: Any = None, step: float = 0.1) -> torch.Tensor:
        """Age from shape: the age (years) whose predicted coefficients are closest.

        Minimises ``Σ_j (b_j − f_j(age, sex))² / σ²_j`` (σ²: the residual variances of the fit)
        over a grid of ``step`` years across the training ages. Without ``sex`` for a
        regression fitted with sexes, both are tried and the closer one wins.

        Args:
            shapes: (B, K) coefficients or (B, N, 3) vertex sets (or one unbatched).
            sex: optional (B,) sexes.
            step: grid step in years.

        Returns:
            (B,) ages, or a scalar for unbatched input.
        """
        fit = self._require_fit()
        c, batched = coefficients(self.model, shapes)
        b = c.detach().double().cpu().numpy()
        if b.shape[1] != fit.beta.shape[1]:
            raise ShapeError(
                f"shapes: expected {fit.beta.shape[1]} coefficients (as fitted), got {b.shape[1]}"
            )
        lo, hi = self.age_range_
        grid = np.arange(lo, hi + 0.5 * step, step)
        w = 1.0 / np.maximum(fit.residual_var, 1e-12)
        sexes = [None] if not self.with_sex else ([0.0, 1.0] if sex is None else [None])
        given = None if sex is None else _sex_codes(sex, b.shape[0])
        best = np.full(b.shape[0], np.inf)
        age = np.zeros(b.shape[0])
        for code in sexes:
            if given is not None:
                curves = [self._predict(fit, grid, np.full(len(grid), g)) for g in given]
                cost = np.stack([(((b[i] - cv) ** 2) * w).sum(1) for i, cv in enumerate(curves)])
            else:
                s = None if code is None else np.full(len(grid), code)
                curve = self._predict(fit, grid, s)  # (G, K)
                cost = (b**2 * w).sum(1)[:, None] - 2 * (b * w) @ curve.T + (curve**2 * w).sum(1)
            idx = cost.argmin(1)
            val = cost[np.arange(len(idx)), idx]
            better = val < best
            best[better], age[better] = val[better], grid[idx][better]
        out = torch.from_numpy(age)
        return out if batched else out[0]


@dataclass
class AgeCrossValidation:
    """Cross-validated error of the age estimate from shape (:meth:`AgeRegression.estimate_age`).

    Attributes:
        mae: mean absolute error, years.
        rmse: root-mean-square error, years.
        predicted: (S,) held-out estimates, years, in input order.
        ages: (S,) true ages, years.
        by_group: label → (mean absolute error, count) for the age groups ``groups``.
    """

    mae: float
    rmse: float
    predicted: np.ndarray
    ages: np.ndarray
    by_group: dict[str, tuple[float, int]]


def age_cross_validation(
    model: Any,
    coeffs: Any,
    ages: Any,
    sex: Any = None,
    *,
    basis: str = "spline",
    folds: int = 5,
    seed: int = 0,
    groups: Sequence[float] = (0.0, 12.0, 22.0, 61.0),
    use_sex: bool = True,
) -> AgeCrossValidation:
    """k-fold cross-validated error of the age estimated from shape.

    Each fold fits an :class:`AgeRegression` (its knot count chosen by an inner cross-validation
    on the training part only) and estimates the held-out shapes' ages (with their sex when
    ``use_sex``).

    Args:
        model: the LinearModel.
        coeffs: (S, K) coefficients or (S, N, 3) vertex sets.
        ages: (S,) years.
        sex: optional (S,).
        basis: "linear" or "spline".
        folds: number of folds (≥ 2).
        seed: fold assignment.
        groups: lower bounds of the age groups of ``by_group`` (thesis Table 5.3's by default).
        use_sex: give the estimate the held-out shapes' sex.

    Returns:
        :class:`AgeCrossValidation`.
    """
    c, _ = coefficients(model, coeffs)
    a = _ages(ages)
    if len(a) != c.shape[0]:
        raise ShapeError(f"ages: expected {c.shape[0]} ages, got {len(a)}")
    s = _sex_codes(sex, len(a))
    order = np.random.default_rng(seed).permutation(len(a))
    pred = np.zeros(len(a))
    for fold in np.array_split(order, int(folds)):
        train = np.setdiff1d(order, fold)
        reg = AgeRegression(model, basis=basis).fit(
            c[train], a[train], None if s is None else s[train]
        )
        held_sex = None if (s is None or not use_sex) else s[fold]
        pred[fold] = reg.estimate_age(c[fold], sex=held_sex).numpy()
    err = pred - a
    bounds = list(groups) + [math.inf]
    by_group = {}
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        sel = (a >= lo) & (a < hi)
        label = f"{lo:g}+" if hi == math.inf else f"{lo:g}-{hi:g}"
        if sel.any():
            by_group[label] = (float(np.abs(err[sel]).mean()), int(sel.sum()))
    return AgeCrossValidation(
        float(np.abs(err).mean()), float(np.sqrt((err**2).mean())), pred, a, by_group
    )


def growth_sequence(
    model: Any,
    ages: Sequence[float] = GROWTH_SEQUENCE_AGES,
    path: str | None = None,
    *,
    regression: AgeRegression | None = None,
    sex: Any = None,
    views: Sequence[Any] = ("front", "side"),
    size: int = 160,
) -> np.ndarray:
    """A PNG strip of the heads the age regression predicts, one column per age (Fig. 4.28).

    Args:
        model: a fitted :class:`AgeRegression` (it carries its shape model), or the LinearModel
            with ``regression=`` given.
        ages: years, one column each (default 2, 5, 10, 15, 20, 40, 60, 80).
        path: also write the PNG there.
        regression: the fitted regression when ``model`` is the shape model.
        sex: the sex of the sequence (None: the training mix).
        views: one row per view.
        size: pixels per panel.

    Returns:
        (H, W, 3) uint8 image; all panels share one framing, so sizes compare across ages.
    """
    from torchcranio.rendering import render, save_png, view_rotation
    from torchcranio.rendering.grid import image_grid, label_image

    reg = model if isinstance(model, AgeRegression) else regression
    if reg is None:
        raise ParameterError("regression: pass a fitted AgeRegression (as model or regression=)")
    lin = as_linear_model(reg.model)
    if lin.triangles is None:
        raise ParameterError("model: growth_sequence needs a model with triangles")
    a = [float(x) for x in ages]
    if not a:
        raise ParameterError("ages: expected at least one age")
    heads = reg.heads(np.asarray(a), sex=None if sex is None else [sex] * len(a)).detach()
    rows = []
    for view in views:
        rot = torch.as_tensor(view_rotation(view), dtype=heads.dtype)
        cam = heads @ rot.T
        lo = cam[..., :2].amin(dim=(0, 1)).numpy()
        hi = cam[..., :2].amax(dim=(0, 1)).numpy()
        pad = 0.05 * float((hi - lo).max())
        bounds = (lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad)
        rows.append(
            [
                label_image(
                    render(h, lin.triangles, view=view, size=size, bounds=bounds), f"{x:g} y"
                )
                for h, x in zip(heads, a)
            ]
        )
    img = image_grid(rows)
    if path is not None:
        save_png(img, str(path))
    return img
