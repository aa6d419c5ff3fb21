"""Every setting of a refinement, grouped by the part that reads it, with named presets.

``confs`` holds the presets: ``default`` (fast dense-grid field) and ``paper`` (the NeuS MLP
field with the paper's sample counts, for comparisons). ``apply_overrides`` takes
``--set section.key=value`` strings and checks their types; ``validate`` checks every value
against ``BOUNDS`` (and the choices of the ``Literal`` settings), so a setting outside what the
code can run is one clear line before any work, not a failure half-way.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Any, Literal

from . import ColporfError


@dataclass
class PoseConfig:
    model: Literal["porf", "per-frame"] = "porf"  # shared MLP residual field, or free per-frame residuals
    hidden: int = 256  # PoRF MLP width (paper: 256)
    layers: int = 2  # PoRF hidden layers after the input layer (paper: 2)
    alpha: float = 0.01  # output scale of the residual (paper: 0.01)
    lr: float = 5e-3  # Adam learning rate of the pose parameters, cosine-decayed (paper: 5e-4, constant)
    average: float = 0.2  # the result is the mean residual over this final fraction of the iterations
    # (iterate averaging: Adam's step-to-step jitter averages out; 0 = the last iterate)
    precondition: bool = False  # CamP-style: residual directions scaled to equal effect on the projections
    precondition_pad: float = 0.1  # its padding, relative to the mean eigenvalue (bounds weak directions)
    start: float = 0.2  # fraction of the iterations before poses move: photometric gradients of the
    # initial sphere are noise (rendering-only runs from the start diverge: 45 deg on the bundled scene)


@dataclass
class IntrinsicsConfig:
    mode: Literal["none", "focal-pp", "all"] = "all"  # what of each COLMAP camera is refined (all: + distortion)
    max_focal: float = 0.03  # bound on the relative focal change (tanh-limited)
    max_pp: float = 0.04  # bound on the principal point shift, fraction of the shorter image side
    max_dist: float = 0.05  # bound on the change of each distortion parameter ('all' only)
    prior: float = 1e-3  # weight of the quadratic prior pulling the residual towards zero
    lr: float = 1e-3  # Adam learning rate of the (unit-less, pre-tanh) residual
    start: float = 0.25  # fraction of the iterations before intrinsics move (geometry first)


@dataclass
class FeatureConfig:
    densify: bool = True  # re-extract denser SIFT (private workspace) and match it on the verified pairs
    max_features: int = 20000  # SIFT features per image when densifying (COLMAP default: 8192)
    peak_threshold: float = 0.002  # SIFT peak threshold when densifying (COLMAP default: 0.0067), raised where the
    # images hold more features than the cap below allows (features/sift_ba.py: peak_threshold)
    max_image_size: int = 2400  # SIFT runs on images downscaled to this longest side (COLMAP: 3200)
    sift_pixels: float = 2e8  # max_image_size is lowered (not below 1024) until the images' pixels at that size
    # sum to at most this: extraction time grows with them (96 photos of 12 MP: 1666 px; DTU, tank, mouse: below)
    match_budget: float = 1e11  # features per image <= sqrt(budget / verified pairs): 9.2k for 1176 pairs
    match_work: float = 1.2e7  # ... and <= match_work / verified pairs, not below 1024: past 1440 pairs (a video
    # matched exhaustively) matching time grows with pairs x features (per pair on 2 cores: 0.21 s at 10k
    # features, 0.11 s at 4.7k); 2.7k for 4500 pairs. DTU scan65, tank and mouse (<= 1231 pairs) stay below both
    guided: bool = False  # match each verified pair only near the epipolar lines of the fundamental matrix the
    # user's database verified it with (features/guided.py) instead of every keypoint against every one (COLMAP's
    # matcher). Opt-in: DTU scan65 at 1600x1200 0.1347 against 0.1359 deg, 384 against 450 s (matching 116 against
    # 242 s; 2.7x the verified matches, so the BA rounds take longer); at 800x600 no faster and 0.168 against
    # 0.129 deg (2026-12-22, docs/measurements.md)
    guided_band_px: float = 8.0  # half-width of that band, widened to twice the pair's own inliers' 95th-percentile
    # distance from their lines (up to 32 px; beyond, or without a fundamental matrix, COLMAP's matcher)
    chunk_images: int = 8  # images per extraction call (progress granularity)
    chunk_pairs: int = 64  # image pairs per matching call (progress granularity)
    min_images: int = 3  # a camera group refines its intrinsics only if seen in this many images
    min_obs_focal: int = 300  # ... and with this many triangulated observations (focal, principal point)
    min_obs_distortion: int = 3000  # observations before distortion is freed too
    radial_k2: bool = True  # a SIMPLE_RADIAL camera whose distortion is freed gains k2 (written as RADIAL)
    bundle_adjust: bool = True  # pycolmap BA (intrinsics freed as intrinsics.mode says) first
    user_tracks: bool = True  # with densify: the stage once more on the database's own matches, kept where the
    # held-out pairs prefer it significantly (tank 0.868 -> 0.800 px held out; plain scene 0.43 -> 0.16 deg)
    max_rounds: int = 6  # BA + re-triangulation rounds, while the tracks grow by >= 2 %
    threads: int = 2  # CPU threads of the extraction, matching and BA
    refine_rigs: bool = False  # the BA also refines each multi-camera rig's non-reference sensor_from_rig
    # (kept only as the held-out pairs decide, like the rest of the stage); else they stay as given
    refit: bool = True  # once every stage is decided, fit the chosen feature stage again with the held-out
    # pairs' matches too (DTU scan65: 0.173 -> 0.162 deg with every pair fitted)


@dataclass
class KeypointConfig:
    adjust: bool = True  # adjust the feature stage's keypoints and redo its BA; kept if the held-out pairs prefer it
    descriptor: Literal["ncc", "orientations"] = "ncc"  # intensity windows, or pooled gradient orientations
    patch: int = 7  # side of the intensity window (px of the stored images, <= render.max_image_size)
    max_offset: float = 4.0  # bound on a keypoint's move (stored px)
    affine: bool = True  # also fit an affine correction of each window (the warp the SIFT frames miss)
    iters: int = 20  # Levenberg-Marquardt iterations
    cauchy: float = 0.5  # scale of the Cauchy loss on the descriptor distance (unit descriptors: 0..2)
    min_contrast: float = 0.01  # intensity std (0-1) below which a window is textureless and stays
    chunk: int = 20000  # keypoints per sub-problem (whole tracks; ncc: ~10 kB each, orientations: 1/32 as many)


@dataclass
class FeaturemetricConfig:
    adjust: bool = False  # featuremetric BA of the decided feature stage (poses, points), kept if the held-out
    # pairs prefer it; off: little on real images (default refine on DTU scan65 0.1284 -> 0.1265 deg, README)
    iters: int = 10  # Levenberg-Marquardt steps
    intrinsics: bool = False  # also the intrinsics the geometric BA freed (DTU scan65 0.1399 -> 0.1448 deg with them)


@dataclass
class FieldConfig:
    kind: Literal["grid", "triplane", "mlp"] = "grid"  # dense multi-resolution grid, K-Planes tri-planes,
    # or the paper's NeuS MLP
    resolutions: tuple[int, ...] = (32, 64, 128)  # grid levels over the contracted cube [-2, 2]^3
    channels: int = 4  # features per grid level
    plane_resolutions: tuple[int, ...] = (64, 128, 256, 512)  # tri-plane levels (kind=triplane)
    plane_channels: int = 4  # features per tri-plane level
    hidden: int = 64  # width of the small SDF and colour heads of the grid field
    geo_features: int = 15  # geometry feature passed from the SDF to the colour head
    coarse_to_fine: tuple[float, float] = (0.05, 0.5)  # progress span over which finer levels fade in
    sphere_radius: float = 0.5  # SDF initialised as a sphere of this radius (NeuS geometric init)
    init_variance: float = 0.3  # inv_s = exp(10 v) at start (NeuS)
    lr: float = 1e-2  # Adam learning rate of the grid (and heads) / MLP field
    mlp_layers: int = 8  # paper SDF MLP depth
    mlp_hidden: int = 256  # paper SDF MLP width
    mlp_freqs: int = 6  # positional encoding frequencies of the paper SDF MLP
    colour_layers: int = 4  # paper colour MLP depth
    colour_hidden: int = 256  # paper colour MLP width


@dataclass
class RenderConfig:
    rays: int = 512  # rays per iteration, drawn from several images
    max_image_size: int = 1600  # longest side of the images kept for the photometric term (area-
    # downscaled, uint8: 5.8 MB per 12 MP photo); rays still use the full-resolution cameras; 0 = full
    images_per_batch: int = 8  # images the rays are drawn from
    samples: int = 48  # stratified samples inside the unit sphere
    samples_outside: int = 16  # samples outside it, uniform in inverse depth (contracted region)
    importance: int = 0  # extra samples per ray drawn from the field's weights (NeuS up-sampling)
    track_rays: float = 0.0  # share of each image's rays cast at its triangulated points' pixels
    surface_samples: int = 0  # extra samples per ray at the surface: around the point's depth on a
    # track ray, from the field's weights on the others (as ``importance``)
    surface_band: float = 0.05  # half-width of the track rays' surface samples, normalised units
    far: float = 100.0  # farthest sample, in normalised units
    eikonal_points: int = 1024  # points for the eikonal term per iteration
    fd_eps: float = 2e-3  # finite-difference step for SDF gradients (contracted units)


@dataclass
class LossConfig:
    colour: float = 1.0  # L1 colour weight
    eikonal: float = 0.1  # eikonal weight (paper: 0.1)
    epipolar: float = 0.1  # epipolar weight (paper: 0.1); 0 disables the term
    surface: float = 0.0  # weight of |SDF| at the track rays' triangulated points (Geo-NeuS); field only
    threshold: float = 20.0  # Sampson inlier threshold in pixels (paper: 20)
    pairs: int = 128  # image pairs per iteration (paper: 20; more is cheap and steadies PoRF)
    matches: int = 256  # matches drawn per pair, with replacement (paper: up to 5000)


@dataclass
class RefineConfig:
    iters: int | None = None  # joint-optimisation iterations; None: the device's default (joint_budget)
    seed: int = 0
    holdout: float = 0.1  # share of the verified pairs that no stage sees: the joint stage is dropped if their
    # matches agree significantly better with the cameras it started from (0: decided on the other matches)
    device: str = "auto"  # auto | cpu | cuda
    warmup: int = 100  # field learning-rate warm-up iterations
    log_every: int = 25  # loss history period
    checkpoint_every: float = 60.0  # seconds between saves of the joint optimisation's state (for --resume)
    time_budget: float = 1500.0  # seconds from the start: an optional step of the feature stage or the refit
    # starts only if it is expected to end within them (refine.Clock), so a capture of many pairs ends in
    # about 30 min on 2 cores; 0: no budget. The joint stage keeps its iterations.
    scheduler: str = ""  # a Dask scheduler's address (--scheduler): SIFT, matching and keypoint adjustment run on
    # its workers (colporf/cluster.py); "": in this process
    pose: PoseConfig = dataclasses.field(default_factory=PoseConfig)
    intrinsics: IntrinsicsConfig = dataclasses.field(default_factory=IntrinsicsConfig)
    features: FeatureConfig = dataclasses.field(default_factory=FeatureConfig)
    keypoints: KeypointConfig = dataclasses.field(default_factory=KeypointConfig)
    featuremetric: FeaturemetricConfig = dataclasses.field(default_factory=FeaturemetricConfig)
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def uses_tracks(self) -> bool:
        """Whether the joint stage reads the start model's track observations (track rays or the
        pose preconditioner); gathering them walks every keypoint of every image."""
        return self.render.track_rays > 0 or self.pose.precondition


CUDA_ITERS = 5000  # the paper's curves (PoRF + epipolar) are flat after 5k of its 50k iterations
CPU_ITERS = 500  # on CPU, where the joint stage is the only refinement (--no-feature-stage)
CPU_ITERS_AFTER_FEATURES = 0  # on CPU after the feature stage: not run. Measured (issues 9, 19;
# benchmarks/curves.py): at 1000-5000 iterations on 2 cores it ends 0-2 % below its start on DTU scan65
# and the plain scene, the held-out gate refused it in the default refine of every scene measured
# (bundled, DTU scan65, plain, tank, mouse), and its 500 iterations took ~2 min a run (the bundled
# scene: 183 s -> 44 s without it, the same output)


def joint_budget(conf: RefineConfig, device_type: str) -> int:
    """The joint optimisation's iterations: ``conf.iters`` where set, else the paper's budget on
    CUDA and, on CPU, none after the feature stage (the smallest budget that is not wasted time)."""
    if conf.iters is not None:
        return conf.iters
    if device_type == "cuda":
        return CUDA_ITERS
    return CPU_ITERS_AFTER_FEATURES if conf.features.bundle_adjust else CPU_ITERS


def paper() -> RefineConfig:
    """The paper-faithful configuration: NeuS MLP field, 64 + 64 importance + 32 outside samples, lr 5e-4."""
    conf = RefineConfig()
    conf.field = FieldConfig(kind="mlp", lr=5e-4)
    conf.render = RenderConfig(samples=64, importance=64, samples_outside=32, images_per_batch=1, track_rays=0.0,
                               surface_samples=0)
    conf.loss.surface = 0.0
    conf.warmup = 500
    return conf


confs = {"default": RefineConfig, "paper": paper}


def apply_overrides(conf: RefineConfig, items: list[str]) -> RefineConfig:
    """Apply ``section.key=value`` (or ``key=value`` for top-level fields), typed like the default."""
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ColporfError(f"--set {item!r}: expected KEY=VALUE")
        *path, name = key.strip().split(".")
        target: Any = conf
        for part in path:
            target = getattr(target, part, None)
            if not dataclasses.is_dataclass(target):
                raise ColporfError(f"--set {item!r}: unknown section {part!r}")
        if not dataclasses.is_dataclass(target) or name not in {f.name for f in dataclasses.fields(target)}:
            raise ColporfError(f"--set {item!r}: unknown setting {key!r}")
        current = getattr(target, name)
        if current is None:  # an optional setting left to its default: typed by its hint's other type
            kind = next(t for t in typing.get_args(typing.get_type_hints(type(target))[name]) if t is not type(None))
        else:
            kind = type(current)
        try:
            if isinstance(current, bool):
                value: Any = {"true": True, "false": False, "1": True, "0": False}[raw.lower()]
            elif isinstance(current, tuple):  # comma list of numbers; empty string for ()
                value = tuple(float(v) if "." in v or "e" in v.lower() else int(v) for v in raw.split(",") if v)
            else:
                value = kind(raw)
        except (ValueError, KeyError):
            raise ColporfError(f"--set {item!r}: {raw!r} is not a valid {kind.__name__}") from None
        setattr(target, name, value)
    return validate(conf)


INF = math.inf
BOUNDS: dict[str, tuple[float, float]] = {  # inclusive ranges; tuples: every element
    "iters": (0, INF), "seed": (0, 2**63 - 1), "holdout": (0, 0.5), "warmup": (0, INF), "log_every": (1, INF),
    "checkpoint_every": (0, INF), "time_budget": (0, INF),
    "pose.hidden": (1, 4096), "pose.layers": (0, 16), "pose.alpha": (1e-9, 1), "pose.lr": (0, 1),
    "pose.average": (0, 1), "pose.start": (0, 0.99), "pose.precondition_pad": (1e-6, 1e6),
    "intrinsics.max_focal": (0, 0.5), "intrinsics.max_pp": (0, 0.5), "intrinsics.max_dist": (0, 1),
    "intrinsics.prior": (0, INF), "intrinsics.lr": (0, 1), "intrinsics.start": (0, 0.99),
    "features.max_features": (1, 10**6), "features.peak_threshold": (1e-6, 1), "features.max_image_size": (16, 10**5),
    "features.sift_pixels": (1, INF), "features.match_budget": (1, INF), "features.match_work": (1, INF),
    "features.chunk_images": (1, 10**6), "features.guided_band_px": (0.5, 32), "features.chunk_pairs": (1, 10**6),
    "features.min_images": (1, INF), "features.min_obs_focal": (0, INF), "features.min_obs_distortion": (0, INF),
    "features.max_rounds": (1, 100), "features.threads": (1, 1024),
    "keypoints.patch": (3, 31), "keypoints.max_offset": (0.1, 16), "keypoints.iters": (1, 1000),
    "keypoints.cauchy": (1e-3, 10), "keypoints.min_contrast": (0, 1), "keypoints.chunk": (1, 10**7),
    "featuremetric.iters": (1, 1000),
    "field.resolutions": (2, 1024), "field.channels": (1, 64), "field.plane_resolutions": (2, 8192),
    "field.plane_channels": (1, 64), "field.hidden": (1, 4096), "field.geo_features": (1, 1024),
    "field.coarse_to_fine": (0, 1), "field.sphere_radius": (0.01, 0.99), "field.init_variance": (-1, 1),
    "field.lr": (0, 1), "field.mlp_layers": (2, 32), "field.mlp_hidden": (1, 4096), "field.mlp_freqs": (0, 16),
    "field.colour_layers": (1, 32), "field.colour_hidden": (1, 4096),
    "render.rays": (1, 10**6), "render.max_image_size": (0, 10**5), "render.images_per_batch": (1, 10**4),
    "render.samples": (2, 4096), "render.samples_outside": (0, 4096), "render.importance": (0, 4096),
    "render.track_rays": (0, 1), "render.surface_samples": (0, 4096), "render.surface_band": (1e-4, 1),
    "render.far": (1.5, 1e6), "render.eikonal_points": (2, 10**7), "render.fd_eps": (1e-6, 0.1),
    "loss.colour": (0, INF), "loss.eikonal": (0, INF), "loss.epipolar": (0, INF), "loss.threshold": (1e-3, INF),
    "loss.pairs": (1, 10**6), "loss.matches": (1, 10**6), "loss.surface": (0, INF),
}
NON_EMPTY = {"field.resolutions", "field.plane_resolutions"}


def _check(key: str, value: Any, hint: Any) -> None:
    choices = typing.get_args(hint) if typing.get_origin(hint) is Literal else ()
    if choices and value not in choices:
        raise ColporfError(f"setting {key} = {value!r}: must be one of {', '.join(map(str, choices))}")
    items = value if isinstance(value, tuple) else (value,)
    if key in NON_EMPTY and not items:
        raise ColporfError(f"setting {key} must not be empty")
    if key == "field.coarse_to_fine" and (len(items) != 2 or items[0] > items[1]):
        raise ColporfError(f"setting {key} = {value!r}: needs two fractions, start <= end")
    low, high = BOUNDS.get(key, (-INF, INF))
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        if key in NON_EMPTY and not float(v).is_integer():
            raise ColporfError(f"setting {key} = {value!r}: resolutions are whole numbers")
        if not math.isfinite(v):
            raise ColporfError(f"setting {key} = {value!r}: must be a finite number")
        if not low <= v <= high:
            raise ColporfError(f"setting {key} = {value!r}: must be between {low:g} and {high:g}")


def validate(conf: RefineConfig) -> RefineConfig:
    """Every setting within what the code can run (``BOUNDS``, ``Literal`` choices), else ColporfError."""
    def walk(obj: Any, prefix: str) -> None:
        hints = typing.get_type_hints(type(obj))
        for f in dataclasses.fields(obj):
            value, key = getattr(obj, f.name), prefix + f.name
            if dataclasses.is_dataclass(value):
                walk(value, key + ".")
            else:
                _check(key, value, hints[f.name])

    if conf.device not in ("auto", "cpu", "cuda"):
        raise ColporfError(f"setting device = {conf.device!r}: must be one of auto, cpu, cuda")
    walk(conf, "")
    return conf
