"""The model-building job: a folder of scans with landmarks → a model file and a quality report.

:func:`build_from_scans` runs registration per scan (resumable, failure-tolerant; a loop, a
process pool or a Dask cluster), then GPA and (weighted) PCA, and writes the model natively with
a JSON/markdown report (compactness, generalisation, specificity, per-scan QC). The command
``torchcranio build CONFIG.yaml`` runs the same job from a YAML file.
"""

from torchcranio.pipeline.build import BuildResult, build_from_scans
from torchcranio.pipeline.config import BuildConfig, load_config
from torchcranio.pipeline.jobs import read_registered, register_item
from torchcranio.pipeline.synth_scans import write_synthetic_scans

__all__ = [
    "BuildConfig",
    "BuildResult",
    "build_from_scans",
    "load_config",
    "read_registered",
    "register_item",
    "write_synthetic_scans",
]
