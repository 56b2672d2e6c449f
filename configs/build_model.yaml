# Configuration of `torchcranio build` / torchcranio.pipeline.build_from_scans.
# Every key but `scans` and `output` is optional; the values below are the defaults, except
# `paths_relative_to`. A fresh start: `torchcranio synth-scans scans --n 10` writes ./scans, then
# `torchcranio build configs/build_model.yaml` writes ./build (both in the current folder).

# Relative paths below are read from this file's folder (config, the default) or from the
# folder the command runs in (cwd).
paths_relative_to: cwd

# The scans: a folder (every .obj/.ply/.stl/.off/.glb/.gltf file in it, each with a landmark file
# <stem>.json, <stem>.pp or <stem>_landmarks.json next to it), or a list of paths, or a list of
# {mesh: PATH, landmarks: PATH, name: ID} entries. Landmarks: name → [x, y, z] (mm) or
# name → scan vertex index (JSON), or MeshLab .pp; names must match the template's.
scans: scans/

# The output folder: registered/<scan>.safetensors (+ .ply) per finished scan, the model file,
# report.json and report.md, and cache/ (the template, so that a rerun need not make it again).
output: build/

# The template: the synthetic head at a geodesic resolution (synthetic: 30), or a mesh file with a
# landmark file (name → template vertex index, or positions that snap to the nearest vertex):
#   template: {mesh: template.ply, landmarks: template_landmarks.json}
# A model of part of the template (face scans): add e.g. regions: [face, eyes, nose, mouth].
template:
  synthetic: 30

# Scans without a landmark file fail (true) or are placed by CPD-rigid (false).
require_landmarks: true

registration:
  # icpd | cpd_lb | sacpd_lb (torchcranio.registration.register). The method and its options are
  # checked before any scan is read (e.g. beta: -1 is refused at once).
  method: cpd_lb
  # Options of register(): those of the method map onto its dataclass (ICPD, CPDLB, SACPDLB in
  # torchcranio.registration.options: beta, lam, w, max_points, low_rank, seed; icpd: max_iter
  # (or max_loops), tol, hysteresis, trim, adapt, adapt_stiffness, parts, gp_fit; cpd_lb:
  # nonrigid (or cpd_nonrigid); sacpd_lb: trim), the rest are register()'s own keywords
  # (lb_stiffness, max_distance, project_onto, fill, template_region, fine, units, ...).
  options: {}
  # 2: register every scan again, the fine stage started from a model of the first pass's
  # accepted results (fine: {model_prior: true}; torchcranio.pipeline.second_pass); the model
  # is built from the second pass. Needs 3 accepted first-pass scans (else the first pass is used).
  passes: 1

# Scans whose QC exceeds a limit (mm) are kept on disk but left out of the model (null: no limit).
qc:
  max_nearest_point_error: null
  max_landmark_error: null
  registration_checks: true   # reject a scan whose registration QC failed (res.qc["passed"])
  min_vertex_support: 0.5     # with registration.options.fill: null, refuse a model in which a
                              # vertex is supported by fewer than this fraction of the scans

model:
  file: model.safetensors     # native safetensors + JSON (torchcranio.load reads it)
  weighted: true              # weighted PCA with the triangle-area mass (thesis eq. 4.5)
  scale: false                # GPA with scale (size removed); head size carries age, so kept
  n_components: null          # keep at most this many (null: all, at most scans - 1)

metrics:
  enabled: true               # compactness, generalisation, specificity in the report
  max_components: null        # curves up to this many components (null: all)
  n_samples: 200              # specificity samples
  seed: 0

execution:
  executor: serial            # serial | processes (a local process pool) | dask
  workers: 1                  # processes, or LocalCluster workers for dask
  threads: 1                  # torch intra-op threads per registration (null: leave torch's)
  address: null               # dask scheduler address (tcp://host:8786); null: a LocalCluster
                              # (its workers need torchcranio and must see the scan paths)
  dask_processes: true        # LocalCluster workers as processes (false: threads)

texture:                      # colour model (thesis §4.5)
  mode: null                  # null (shape only) | vertex (per-vertex colours) | uv (texture maps)
  size: 1024                  # uv: side of each scan's texture map, pixels
  dilation: 4                 # uv: pixels of seam dilation around the layout's charts

resume: true                  # skip scans whose result is on disk with the same fingerprint
save_meshes: true             # also write registered/<scan>.ply for viewing
progress: false               # a progress bar

# Per-scan metadata for sub-models (null: none): a CSV with a header and one row per scan, its
# `scan` column the scan names (as in registered/<scan>), then sex, age or any other columns.
metadata: null

# Sub-models (thesis §4.7.2; null: none), each built after the main model from the scans it
# selects and saved as submodels/<name>.safetensors, with its curves in submodels.png. A value
# is a subset expression over the metadata columns (comparisons, `in [...]`, and/or/not; never
# run as Python) or {where: EXPR, region: NAME or [NAMES]} for a region of the template:
#   submodels:
#     male: "sex == 'M'"
#     under_15: "age < 15"
#     cranium: {region: cranium}
#     children_cranium: {where: "age < 15", region: cranium}
submodels: null
