"""Population analysis and clinical use of head models (thesis §4.7–4.8).

- Distances that mean what they say: :func:`mahalanobis` (D over the first k components with its
  χ_k percentile, p-value and z-scores), per-vertex deviation maps (:func:`normal_deviation`,
  :func:`render_deviation`).
- Sub-models: metadata tables and safe subset expressions (:func:`read_metadata`,
  :func:`evaluate_expression`), demographic and regional sub-models and their comparison
  (:func:`build_submodels`, :func:`submodel_metrics`, :func:`plot_submodel_metrics`).
- Age: :class:`AgeRegression` (linear or natural-spline basis), age from shape
  (:meth:`AgeRegression.estimate_age`, :func:`age_cross_validation`), :func:`growth_sequence`.
- Anthropometry: :func:`measurements` and :func:`growth_ratio` (eq. 4.14), :func:`growth_table`.
- Outcome assessment: :func:`assess`, :func:`outcome_table`, :func:`register_to_model`, and
  :func:`assess_scans` (raw scans → registration → distances, JSON and pictures; the command
  ``torchcranio assess``).

Layering: this package uses models, building, registration and io; the pipeline and the command
line use it; models never import it.
"""

from torchcranio.analysis.age import (
    BASES,
    GROWTH_SEQUENCE_AGES,
    AgeCrossValidation,
    AgeRegression,
    age_cross_validation,
    growth_sequence,
    natural_spline_basis,
)
from torchcranio.analysis.anthropometry import (
    MEASUREMENTS,
    REQUIRED_LANDMARKS,
    growth_ratio,
    head_circumference,
    measurements,
)
from torchcranio.analysis.assessment import (
    Assessment,
    assess,
    format_outcome_table,
    outcome_table,
    plot_assessment,
    register_to_model,
)
from torchcranio.analysis.deviation import (
    deviation_colors,
    marginal_normal_sd,
    mean_normals,
    normal_deviation,
    render_deviation,
)
from torchcranio.analysis.distance import (
    DEFAULT_COMPONENTS,
    MahalanobisResult,
    align_to_model,
    chi_percentile,
    coefficients,
    mahalanobis,
)
from torchcranio.analysis.growth import GrowthRow, format_growth_table, growth_table
from torchcranio.analysis.scan_assessment import ScanAssessment, assess_scans
from torchcranio.analysis.submodels import (
    SubModel,
    SubModelSpec,
    build_submodel,
    build_submodels,
    parse_submodel_specs,
    plot_submodel_metrics,
    submodel_metrics,
)
from torchcranio.analysis.subsets import (
    MetadataTable,
    evaluate_expression,
    parse_expression,
    read_metadata,
)

__all__ = [
    "DEFAULT_COMPONENTS",
    "MahalanobisResult",
    "mahalanobis",
    "chi_percentile",
    "coefficients",
    "align_to_model",
    "mean_normals",
    "marginal_normal_sd",
    "normal_deviation",
    "deviation_colors",
    "render_deviation",
    "MetadataTable",
    "read_metadata",
    "parse_expression",
    "evaluate_expression",
    "SubModelSpec",
    "SubModel",
    "parse_submodel_specs",
    "build_submodel",
    "build_submodels",
    "submodel_metrics",
    "plot_submodel_metrics",
    "BASES",
    "AgeRegression",
    "AgeCrossValidation",
    "age_cross_validation",
    "natural_spline_basis",
    "growth_sequence",
    "GROWTH_SEQUENCE_AGES",
    "MEASUREMENTS",
    "REQUIRED_LANDMARKS",
    "measurements",
    "head_circumference",
    "growth_ratio",
    "GrowthRow",
    "growth_table",
    "format_growth_table",
    "Assessment",
    "assess",
    "plot_assessment",
    "outcome_table",
    "format_outcome_table",
    "register_to_model",
    "ScanAssessment",
    "assess_scans",
]
