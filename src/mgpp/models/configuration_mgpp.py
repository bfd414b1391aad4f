"""Agent configuration: the method flag (ablation rows), the two size presets, loss weights.

Every ablation of the paper is one `method` away (`METHOD_SPECS`); every network size is one `preset`
away (`make_config`). The config round-trips through JSON (`to_dict` / `from_dict`), which is what a
checkpoint's config.json holds.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import types
import typing
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from mgpp.data.labels import DEFAULT_CLASSES
from mgpp.errors import UserError
from mgpp.geometry.voxel import CPU_VOXEL_SIZE, PAPER_VOXEL_SIZE
from mgpp.models.encoder import EncoderConfig
from mgpp.models.gaussians import GaussianConfig
from mgpp.models.inputs import InputConfig
from mgpp.models.language import LanguageConfig
from mgpp.models.policy import PolicyConfig
from mgpp.models.world_model import DeformationConfig
from mgpp.render.projection import EPS2D
from mgpp.sim.types import CAMERAS


@dataclass(frozen=True)
class MethodSpec:
    gaussians: bool  # Gaussian regressor on the shared feature volume, L_Recon
    instance_logits: bool  # task-oriented Gaussians: per-Gaussian class logits, L_Task
    world_model: str  # "none" | "single" (one field, both arms' actions) | "hierarchical" (leader/follower)
    summary: str  # one line for --help and reports


# The encoder is the same for every method (PerAct2 included), so a row differs from the next only by
# the branch it adds: the comparison measures the world model, not a different backbone.
METHOD_SPECS: dict[str, MethodSpec] = {
    "peract2": MethodSpec(False, False, "none", "PerAct2: policy on the voxel features, L_BC only"),
    "gs": MethodSpec(True, False, "none", "+ Gaussian regressor, L_Recon"),
    "manigaussian": MethodSpec(
        True, False, "single", "+ one deformation field on both arms' actions, L_Pred"
    ),
    "task_gs": MethodSpec(True, True, "single", "+ instance logits and L_Task, single deformation field"),
    "mgpp": MethodSpec(True, True, "hierarchical", "full: task-oriented Gaussians + leader/follower model"),
}
METHODS = tuple(METHOD_SPECS)
PRESETS = ("cpu", "paper")
BEYOND_BOUNDS = ("score", "ignore", "empty")  # render.beyond_bounds


@dataclass
class RenderConfig:
    cameras: tuple[str, ...] = tuple(CAMERAS)  # supervision cameras, drawn from per step (any stored one)
    views_per_step: int = 1  # cameras rendered per sample and step (paper: one randomly selected view)
    resolution: int | None = None  # render size; None = the dataset's, smaller = area-downsampled images
    background: float = 0.0  # RGB behind all Gaussians (the sim's far background is dark)
    learned_background: int = 0  # > 0: a learned background image per supervision camera, this many pixels a
    # side, upsampled to the render size, behind the Gaussians (what lies outside the scene bounds: floor,
    # walls, the robots' bases); 0: the constant `background`
    background_logit: float = 0.0  # background-class logit behind all Gaussians. 0: uncovered pixels are
    # uniform, a constant ln K in L_Task with no gradient (argmax still says background); > 0 makes empty
    # space background but every covered pixel must outvote it (measured: 5 kept the map all background)
    backend: str = "auto"  # mgpp.render backend: gsplat on CUDA, the C++ kernel on CPU
    beyond_bounds: str = "score"  # L_Recon's and L_Pred's pixels whose depth lies beyond the scene
    # bounds, where no Gaussian is: "score" them against the image (so the floor and walls pull the
    # Gaussians at the table's edge to grow and shift over them), "ignore" them (nothing then stops a
    # prediction covering them), or score them against the "empty" background: render the bounds and
    # leave the rest empty (runs CC, CD, CE in docs/experiments.md)
    eps2d: float = EPS2D  # px^2 low-pass added to every splat's 2D covariance: 0.3 (3DGS, gsplat) spreads
    # even a point over ~1 px, which caps pixel-aligned renders near 22 dB; 0.03 lets a splat stay within
    # its pixel (bench/render_ceiling.py --eps2d; docs/experiments.md, "Render ceiling")


@dataclass
class LossConfig:
    # L = L_BC + recon * L_Recon + task * L_Task + pred * L_Pred. Defaults are upstream's (AY scripts):
    # L_BC + 0.01 * (L_rgb + 0.1 * (0.99 * (0.6 L_leader + 0.4 L_follower) + 0.01 L_mask)).
    recon: float = 0.01  # lambda_Recon: current-scene photometric MSE
    task: float = 1e-5  # lambda_Task: instance-map cross-entropy (0.01 * 0.1 * 0.01 upstream)
    pred: float = 9.9e-4  # lambda_Pred: future-scene prediction (0.01 * 0.1 * 0.99 upstream)
    leader_share: float = 0.6  # L_Pred = leader_share * L_leader + follower_share * L_follower
    follower_share: float = 0.4  # (a single world model uses its one prediction at weight 1)
    pred_labels: float = 1.0  # weight of the predicted next instance map's CE inside L_follower
    pred_warmup_steps: int = 2000  # L_Pred is off before this step (upstream dynamics warm-up)
    task_warmup_steps: int = 5000  # L_Task is off before this step (upstream: 3000 after the dynamics)
    trans_sigma: float = 0.0  # L_BC's translation target: a Gaussian of this std (voxels) around the expert's
    # voxel, so near misses cost less than far ones (RVT's heatmaps); 0 = one-hot (PerAct, upstream)


@dataclass
class AgentConfig:
    method: str = "mgpp"  # one of METHODS: which branches and losses are on
    preset: str = "cpu"  # the size preset this config was made from (informational)
    seed: int = 0  # seeds supervision-view and anchor draws (with the step), and the init
    lang_dim: int = 384  # token width of the text encoder (all-MiniLM-L6-v2: 384; CLIP text: 512)
    classes: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_CLASSES))  # instance label set
    inputs: InputConfig = field(default_factory=InputConfig)
    language: LanguageConfig = field(default_factory=LanguageConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    gaussians: GaussianConfig = field(default_factory=GaussianConfig)
    deformation: DeformationConfig = field(default_factory=DeformationConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        if self.method not in METHOD_SPECS:
            raise UserError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.render.views_per_step < 1:
            raise UserError(f"render.views_per_step must be >= 1, got {self.render.views_per_step}")
        if self.render.beyond_bounds not in BEYOND_BOUNDS:
            raise UserError(
                f"unknown render.beyond_bounds {self.render.beyond_bounds!r}; choose one of {', '.join(BEYOND_BOUNDS)}"
            )
        if self.render.beyond_bounds != "score" and self.render.learned_background:
            raise UserError(
                f"render.beyond_bounds {self.render.beyond_bounds!r} leaves nothing for render.learned_background "
                "to learn; use one of them"
            )
        if not self.render.eps2d > 0:
            raise UserError(f"render.eps2d must be > 0 (px^2), got {self.render.eps2d}")

    @property
    def spec(self) -> MethodSpec:
        return METHOD_SPECS[self.method]

    @property
    def num_classes(self) -> int:
        return max(self.classes.values()) + 1

    @property
    def cameras_needed(self) -> list[str]:
        """Every camera a sample must carry: the inputs', the anchor cameras and the supervision ones."""
        return list(dict.fromkeys((*self.inputs.cameras, *self.inputs.anchor_sources, *self.render.cameras)))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], path: str = "agent") -> AgentConfig:
        """The config of a JSON object (``path``: what messages call it); one-line UserError if it does not fit."""
        return _from_dict(cls, d, path)


def run_agent_config(full: Any, where: object) -> AgentConfig:
    """The agent config of a run's config.json content ``full``, read from ``where``: a UserError naming
    that file, the key and the value if it is missing or malformed (`check_config_types`)."""
    if not isinstance(full, dict) or "agent" not in full:
        raise UserError(f"{where}: no 'agent' section (is this a config.json that mgpp train wrote?)")
    try:
        return AgentConfig.from_dict(full["agent"])
    except (TypeError, ValueError) as e:  # ValueError: UserError, or a dataclass's own check
        raise UserError(f"{where}: {e}") from None


MOVED = object()  # a retired key whose value now lives elsewhere: accepted whatever it is
# Keys older config.json files hold that the config no longer has: -> the value meaning "off" (accepted
# only with that value; any other is refused, the option is gone) or MOVED.
RETIRED_KEYS: dict[str, dict[str, Any]] = {
    "PolicyConfig": {
        # decoding left the network's config: mgpp.models.decoding.recommended_decoding reads these
        "min_arm_separation": MOVED,
        "keep_arm_order": MOVED,
        "avoid_noop": MOVED,
        # options that lost and no release used (docs/experiments.md: the runs named)
        "arm_exclusion": False,  # run P
        "refine_factor": 0,
        "refine_window": MOVED,
        "refine_hidden": MOVED,  # run Z
        "lang_film": False,  # runs AK, AL
        "lang_voxels": 0,  # runs AN, AO
        "lang_readout": 0,  # run AZ
        "own_gripper": False,  # runs BA, BB
        "pose_proprio": False,  # run F
        "local_patch": 1,  # run N
    },
}


def _migrate(cls_name: str, d: dict[str, Any]) -> dict[str, Any]:
    """Older spellings of options that stay: lang_contrast (dims, 0 = off) and lang_contrast_column (column
    depth, 0 = off) are now language_match, language_match_dims and column_depth."""
    if cls_name != "PolicyConfig" or "lang_contrast" not in d:
        return d
    d = dict(d)
    dims, column = d.pop("lang_contrast"), d.pop("lang_contrast_column", 0)
    d["language_match"] = "none" if not dims else ("column" if column else "features")
    if dims:
        d["language_match_dims"] = dims
    if column:
        d["column_depth"] = column
    return d


def _type_name(hint: Any) -> str:
    """A field's type as a config.json reader would say it: bool, a list of str, int or null, ..."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is type(None):
        return "null"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in args)
    if origin in (tuple, list, collections.abc.Sequence):
        inner = {a for a in args if a is not Ellipsis}
        return f"a list of {_type_name(inner.pop())}" if len(inner) == 1 else "a list"
    if origin is dict:
        return f"an object of {_type_name(args[1])} values" if args else "an object"
    if dataclasses.is_dataclass(hint):
        return f"an object ({hint.__name__})"
    return getattr(hint, "__name__", str(hint))


def _fits(value: Any, hint: Any) -> bool:
    """Whether a JSON value fits a field's declared type (ints count as floats, never bools as numbers)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return True
    if hint is type(None):
        return value is None
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin in (tuple, list, collections.abc.Sequence):
        if not isinstance(value, list | tuple):
            return False
        if origin is tuple and args and args[-1] is not Ellipsis:
            return len(value) == len(args) and all(_fits(v, a) for v, a in zip(value, args, strict=True))
        return not args or all(_fits(v, args[0]) for v in value)
    if origin is dict:
        return isinstance(value, dict) and (not args or all(_fits(v, args[1]) for v in value.values()))
    if dataclasses.is_dataclass(hint):
        return isinstance(value, dict)
    return True  # a type this check does not know: the dataclass decides


def check_config_types(cls: type, d: Any, path: str) -> None:
    """UserError, one line naming the key (``path.key``), the value and the expected type, for the first
    value of the JSON object ``d`` that does not fit ``cls``'s declared field type (a string where a bool
    or a list is expected would otherwise build another network, or crash far from the file). Unknown
    keys are left to the caller."""
    if not isinstance(d, dict):
        raise UserError(f"{path} ({cls.__name__}): expected a JSON object, got {json_type(d)}")
    hints = typing.get_type_hints(cls)
    for key, value in d.items():
        if key in hints and not _fits(value, hints[key]):
            raise UserError(
                f"{path}.{key} = {value!r:.60}: expected {_type_name(hints[key])}, got {json_type(value)}"
            )


def json_type(value: Any) -> str:
    """The JSON name of a parsed value's type (null, bool, int, float, string, list, object)."""
    names = {type(None): "null", bool: "bool", int: "int", float: "float", str: "string"}
    return names.get(type(value)) or ("list" if isinstance(value, list | tuple) else "object")


def _from_dict(cls: type, d: dict[str, Any], path: str) -> Any:
    """Nested dataclass from a JSON dict (``path``: its keys' prefix in messages); tuples come back as
    tuples; unknown keys and values of another type than the field's (`check_config_types`) are an
    error, retired ones (`RETIRED_KEYS`) are accepted when off and refused, in one line, when on."""
    if not isinstance(d, dict):
        raise UserError(f"{path} ({cls.__name__}): expected a JSON object, got {json_type(d)}")
    d = _migrate(cls.__name__, d)
    known = {f.name: f for f in fields(cls)}
    retired = RETIRED_KEYS.get(cls.__name__, {})
    for key in set(d) & set(retired) - set(known):
        off = retired[key]
        if off is not MOVED and d[key] != off:
            raise UserError(
                f"{cls.__name__}: {key}={d[key]!r} is an option this version no longer has (only {off!r}, "
                "off, is accepted); docs/experiments.md keeps its record"
            )
        d = {k: v for k, v in d.items() if k != key}
    unknown = set(d) - set(known)
    if unknown:
        raise UserError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    check_config_types(cls, d, path)
    kwargs = {}
    defaults = cls()
    for name, value in d.items():
        current = getattr(defaults, name)
        if dataclasses.is_dataclass(current):
            kwargs[name] = _from_dict(type(current), value, f"{path}.{name}")
        elif isinstance(current, tuple) and isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def make_config(method: str = "mgpp", preset: str = "cpu", seed: int = 0) -> AgentConfig:
    """The config of `method` at `preset` size.

    paper: upstream's sizes (100^3 voxels, 2048 x 512 latents, 6 + 1 attention blocks, 16,384 Gaussians of
    width 512, leader 256 / follower 512); builds and runs on CPU, slowly (GPU training sizes).
    cpu: small enough to learn on a 2-core laptop in minutes: 50^3 voxels (1.8-2.7 cm), 1,000 patch tokens,
    256 x 128 latents, 4,096 Gaussians, narrow ResNet-FCs, 1x1 translation head (the 3x3x3 head at 64
    channels costs ~27 GMAC at 50^3, more than all the rest), warm-ups at 1/10 of upstream's steps.
    Both presets have the recipe's options on (`policy.local_features`, `policy.in_place_head`,
    `policy.language_match` "column": the instruction matched to the colours observed under each voxel,
    what grounds a named colour, at ~2% of a cpu-preset step): they differ in sizes only.
    """
    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    cfg = AgentConfig(method=method, preset=preset, seed=seed)
    # the recipe's policy options, in both presets (released configs that predate them load them off)
    recipe = {"in_place_head": True, "language_match": "column"}
    if preset == "paper":
        cfg.inputs.voxel_size = PAPER_VOXEL_SIZE
        cfg.policy = dataclasses.replace(cfg.policy, **recipe)
        return cfg
    cfg.inputs.voxel_size = CPU_VOXEL_SIZE
    cfg.encoder = EncoderConfig(stage_channels=(8, 16, 32, 64), out_channels=32)
    cfg.policy = PolicyConfig(
        num_latents=256,
        latent_dim=128,
        arm_self_attn_layers=2,
        joint_self_attn_layers=1,
        latent_heads=4,
        latent_dim_head=32,
        cross_dim_head=32,
        im_channels=32,
        final_dim=32,
        final_kernel=1,
        mlp_dim=128,
        **recipe,
    )
    cfg.gaussians = GaussianConfig(hidden=128, blocks=3, num_points=4096)
    cfg.deformation = DeformationConfig(leader_hidden=64, follower_hidden=128, single_hidden=128, blocks=3)
    cfg.loss = LossConfig(pred_warmup_steps=200, task_warmup_steps=500)
    return cfg


def sharp_gaussians(cfg: AgentConfig) -> AgentConfig:
    """`cfg` with one sharp, pixel-aligned Gaussian per in-bounds pixel of the front and overhead cameras.

    The cpu preset's 4,096 front-anchored Gaussians cannot render either camera sharply even with their
    true colours (bench/render_ceiling.py: ~18 dB front, ~9 dB overhead). Here each Gaussian starts as its
    pixel: its colour (the head predicts a residual), a 1 mm scale, opacity 0.99, and a rasterizer
    low-pass small enough to keep it within that pixel; only the two anchor cameras supervise the renders,
    on the pixels inside the scene bounds. docs/experiments.md, run CD: front and overhead current renders
    25.9 / 26.3 dB in bounds on held-out demos (the preset's, run CB: 13.7 / 12.0), 68% closed loop on lift_tray.
    """
    return dataclasses.replace(
        cfg,
        inputs=dataclasses.replace(cfg.inputs, anchor_camera="front", anchor_cameras=("overhead",)),
        gaussians=dataclasses.replace(
            cfg.gaussians,
            num_points=16384,  # front (~6.9k) + overhead (~9.2k) in-bounds pixels at 128 px: every one once
            anchor_colour=True,  # colour = the anchor pixel's, plus a learned residual
            init_scale=0.001,  # metres: under a pixel's footprint (~6 mm at 1 m), so a splat stays in it
            init_opacity=0.99,  # opaque: the front-most splat of each pixel gives it its colour
        ),
        render=dataclasses.replace(
            cfg.render,
            cameras=("front", "overhead"),  # the anchor cameras: no other view asks to be covered
            eps2d=0.03,  # 3DGS's 0.3 px^2 would blend each pixel with its neighbours (~22 dB at best)
            beyond_bounds="ignore",  # no Gaussian reaches the floor and walls: do not score them (run CD;
            # "empty", run CE, kept the predictions off them but scored lower: 24.2 / 24.9 dB, 44% closed loop)
        ),
    )
