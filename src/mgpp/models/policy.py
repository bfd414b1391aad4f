"""PerAct2-style PerceiverIO bimanual policy on the encoder's feature volume.

Structure (PerAct2, `peract_bimanual/agents/bimanual_peract/perceiver_lang_io.py`, re-written here):
- Conv3D k = s = patch_size patchifies the feature volume d0 [B, C, S^3] to (S/p)^3 tokens of im_channels;
  both arms' proprioception [B, 2, 4] is flattened, projected to im_channels and tiled onto every token;
  the concatenation (2 * im_channels = input_dim) gets a learned 3D positional embedding.
- Language tokens are projected to input_dim (+ their own learned positional embedding) and prepended.
  Padded tokens are masked out of the encoder cross-attention keys (upstream passes no mask).
- Latents [num_latents, latent_dim] cross-attend the input sequence once; the latents are split in two
  halves, index 0 / 1 = arm 0 / 1 (mgpp.sim.types.ARMS order); each half gets its own feed-forward and
  self-attention stack; then joint self-attention over all latents.
- Decoder, per arm (separate weights, as upstream): the voxel-patch tokens cross-attend *that arm's*
  half of the latents. Upsampling (ConvTranspose3d k = s = p) and the 3x3x3 `final` conv on
  cat(d0, upsampled) are shared by the arms (as upstream); the translation head (3x3x3 -> 1) is per arm.
- Rotation / gripper / collision logits per arm from global max pools (d0, that arm's decoded tokens,
  that arm's final volume, that arm's latent half) and the projected proprio, through a per-arm
  LayerNorm + MLP with leaky ReLUs (as PerAct's dense blocks) -> 3 * R + 2 + 2. With `local_features`
  the MLP also reads both volumes at the arm's voxel. Upstream also concatenates spatial-softmax
  keypoints; they are left out here.

Grid layout is [b, c, x, y, z] (mgpp.geometry.voxel), so trans[b, arm].flatten() index = x*S*S + y*S + z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mgpp.errors import UserError
from mgpp.models._checks import shape_error

NUM_ARMS = 2
EXCLUSION_INIT = 4.0  # initial logit penalty at the other arm's most likely voxel (arm_exclusion)
POSE_FEATURES = 9  # per arm with pose_proprio: position scaled to [-1, 1] in the bounds + 6D rotation


@dataclass(frozen=True)
class PolicyConfig:
    patch_size: int = 5  # Conv3D patchify kernel = stride (upstream 5: 100^3 -> 20^3 tokens)
    im_channels: int = 64  # patch-token and proprio width; input tokens are 2 * im_channels (upstream 64)
    num_latents: int = 2048  # Perceiver latents, half per arm (upstream 2048)
    latent_dim: int = 512  # latent width (upstream 512)
    arm_self_attn_layers: int = 6  # self-attention + FF blocks per arm half (upstream depth 6)
    joint_self_attn_layers: int = 1  # blocks over all latents after the per-arm stacks (upstream: one)
    latent_heads: int = 8  # heads of the latent self-attention (upstream 8)
    latent_dim_head: int = 64  # width per latent head (upstream 64)
    cross_heads: int = 1  # heads of the encoder / decoder cross-attention (upstream 1)
    cross_dim_head: int = 64  # width per cross-attention head (upstream 64)
    ff_mult: int = 4  # GEGLU feed-forward hidden = ff_mult * width (perceiver-pytorch default 4)
    input_dropout: float = 0.1  # attention dropout of the encoder cross-attention (upstream 0.1)
    attn_dropout: float = 0.1  # attention dropout of the latent self-attention (upstream 0.1)
    decoder_dropout: float = 0.0  # attention dropout of the decoder cross-attention (upstream 0.0)
    final_dim: int = 64  # channels of the upsampled volume and of the `final` conv (upstream 64)
    final_kernel: int = 3  # kernel of the full-resolution `final` conv and translation heads (upstream 3)
    mlp_dim: int = 256  # hidden width of the rotation / gripper / collision MLP (upstream dense0: 256)
    rotation_bins: int = 72  # R: Euler bins per axis, 5 degrees (upstream 72)
    proprio_dim: int = 4  # per arm: gripper open, two finger joints, time (upstream 4)
    max_lang_tokens: int = 77  # L_max: length of the language positional embedding (CLIP / PerAct: 77)
    latent_init_std: float = 1.0  # std of the learned latents' init (upstream torch.randn: 1.0)
    pos_init_std: float = 0.02  # std of the learned positional embeddings' init
    local_features: bool = False  # rotation/gripper/collision MLP also reads the arm's voxel of the final
    # volume and of d0: the target voxel in training, the predicted one at inference (RVT-2's local read-out).
    # Pools alone do not say *where* the arm goes, and the grasp's yaw and gripper state depend on it.
    local_patch: int = 1  # with local_features: d0 is read over this odd-sized cube of voxels around the
    # arm's voxel, so the MLP sees the local geometry (a handle's direction sets the yaw). 1 = the voxel alone
    # (runs A-M); 5 = 5^3 voxels, 9 x 13 x 7 cm at the cpu preset (docs/experiments.md, run N).
    arm_exclusion: bool = False  # each arm's translation logits lose a learned weight (init
    # EXCLUSION_INIT) times the other arm's heatmap (softmax, detached, scaled to peak 1): the two targets are
    # not the same place. Run M's left arm took the right arm's button on 25% of held-out samples; with this
    # (run P) the heads learned to outbid the penalty and the arms shared a button more often, not less.
    arm_conditioning: bool = False  # the left arm's hidden volume (its translation head, and through
    # the pools its rotation/gripper MLP) also reads a learned function of each voxel's offset from the
    # right arm's target: the expert's in training, the right arm's predicted peak at inference. A relation
    # between the two targets ("of the two named buttons, the one with the larger y is mine") that run M's
    # left arm had not learned. Run R: held-out samples with both arms on one button 29 -> 8 of 141, closed
    # loop 1/25 -> 5/25 on dual_push_buttons. Not with arm_exclusion.
    refine_factor: int = 0  # > 0: a second translation stage around the coarse peak (C2F-ARM's and RVT-2's
    # zoom, here on the same features): a small conv net reads d0 and the arm's hidden volume over a
    # refine_window^3 cube centred on the peak, upsampled this many times per axis, and picks one sub-voxel
    # cell; the action goes to that cell's centre. Trained on windows around the coarse peak (moved just
    # enough to hold the target's voxel: `refine_centre`), the crops inference sees, so it learns to
    # correct one- and two-voxel misses. Run R's arms were within one voxel of the target on 67%
    # of held-out samples but on it on 38%, and a one-voxel error halves dual_push_buttons (replay). 0 = off
    refine_window: int = 5  # with refine_factor: odd side of the cube in coarse voxels (5 = +-2 voxels)
    refine_hidden: int = 32  # with refine_factor: channels of its two 3x3x3 convolutions
    lang_film: bool = False  # the mean of the instruction's token features sets a per-channel scale and
    # shift of the voxel features (FiLM) before the patch tokens and the full-resolution heads read them, a
    # direct path from the words to every voxel beside the one cross-attention that mixes ~10 language
    # tokens into 1000 patch tokens. dual_push_buttons' failures press the wrong button (run AJ's traces: 17
    # of 18); with this (run AK, step 2000 of 2500) 8 of 23, but the arms stalled above the buttons: 2/25.
    # Zero-initialised: training starts from the plain policy
    lang_voxels: int = 0  # > 0: each arm's translation logit at a voxel gains max over the instruction's
    # tokens of <P_arm f(v), Q_arm t> in this many dimensions (f: the voxel's encoder features, t: a token),
    # a word-to-voxel match beside the Perceiver's one cross-attention. Measured (run AN): without it the
    # dual_push_buttons policies ignore the instruction (swapping it moves no target by more than a voxel;
    # the logits change by ~0.01 of a ~50 range), so they press a named pair only by chance (~1/3). Q
    # starts at zero (training starts from the plain policy); 0 = off. With 16 (run AO) the policy still
    # did not read the words within 2500 steps (targets moved in 4% of samples; 32% closed loop)
    lang_contrast: int = 0  # > 0: each arm's translation logit at a voxel gains <P_arm f(v), Q_arm (m - c)>
    # in this many dimensions, m the mean of the instruction's token features, c (`lang_centre`, set by
    # the trainer) the mean of m over the training data's distinct instructions. Whatever all instructions
    # share cancels, so this path can only say what tells one instruction from another: lang_voxels'
    # match grew to a -10..17 logit range in run AP and moved by 1-2 between instructions, a layout prior
    # learned through the tokens every instruction has. Q starts at zero; 0 = off. With 16 (run AR) the
    # term did depend on the words but stayed within -1.0..1.4 of a ~100-wide heatmap after 2500 steps
    lang_contrast_column: int = 0  # > 0 (needs lang_contrast): the match's voxel side P f(v) reads, instead
    # of the encoder features, the colour observed in a 3 x 3 column of the input grid reaching this many
    # voxels below v (`column_colours`: occupancy-weighted mean RGB and the occupied fraction). Targets sit
    # in the air above what they act on (a hover, a press, a grasp from above), where a voxel is empty and
    # its own features say nothing of the colour under it. A probe on run AR's frozen heatmaps
    # (docs/scripts/grounding_probe.py) put the right arm's first target within a voxel on 93% of held-out
    # first frames with this (8 voxels), against 52-68% from d0 at the voxel or in the same column; trained
    # with it (run AS) dual_push_buttons went from AR's 26% closed loop to 80% and 88% on two seed sets
    lang_readout: int = 0  # > 0: the rotation/gripper/collision MLP also reads the instruction: the centred
    # mean token m - c (as lang_contrast's, `lang_centre`) projected to this many dims and layer-normed, so
    # one instruction alone reads as zero. Multi-task runs AX and AY close the right gripper one keyframe
    # early on lift_tray (37-50 of 50 episodes): push_box and dual_push_buttons close it at the hover, where
    # lift_tray descends open first, and the MLP's pools and the features at the target voxel (empty air
    # above a handle or a button) do not say which task it is. 0 = off: with 16 (run AZ) the five-task run
    # fell from AY's 13.6% to 5.2%, its right arm starting every grasping episode closed
    own_gripper: bool = False  # each arm's hidden volume (its translation head and, through the pools and
    # local_features, its rotation/gripper MLP) also reads a learned function of each voxel's offset from
    # that arm's own end effector, where it is now. PerAct's grid shows both grippers alike and the proprio
    # says nothing of where either is, so a head that learned "go where a gripper is" cannot tell its own
    # gripper from the other's: with `--keyframe-starts` the five-task run AY sent the right arm to the left
    # gripper's x-y in 26 of its 41 dual_push_buttons failures. Offsets, not positions (pose_proprio's
    # absolute pose lost on lift_tray, run F): the same rule holds wherever the arm is. Zero-initialised
    # last layer: training starts from the plain heads. At the quickstart's budget on lift_tray (run BA)
    # 1/50 against AV's 10/50, its arms still out of step; AY with it (run BB) 14.8% against 13.6%, the right
    # arm still sent to the left gripper's position (39 of 113 failures, AY 36 of 117)
    in_place_head: bool = False  # a per-arm head says whether the arm changes its gripper where it is now
    # (the target within one voxel of its current voxel and the gripper command flipped: the close at the
    # handles); it reads the pools and the arm's *current* voxel, the same input in training and at
    # inference, where the rotation/gripper MLP reads the target voxel (teacher-forced) and so learns
    # nothing of "here". Decoded, an arm it calls "in place" goes to its current voxel, rotation and
    # gripper read there. lift_tray's closed-loop failures at 50 demos skip that close: 31 of 35 out-of-steps
    # episodes go from open at the handles to closed at the lift height in one move (runs BI-BM), every
    # lift_tray gripper change being in place (144 of 144 arm changes in 50 demos). Off = no such head
    pose_proprio: bool = False  # proprio also holds each arm's current end-effector pose (position in the
    # bounds, 6D rotation: POSE_FEATURES more per arm), beyond PerAct2's gripper + time. Off: on lift_tray it
    # fell from 60% to 8% closed loop, the arms falling out of step (docs/experiments.md, run F).


@dataclass
class PolicyOutput:
    trans: Tensor  # [B, 2, S, S, S] translation logits per arm over the voxel grid
    rot: Tensor  # [B, 2, 3, R] Euler-bin logits per arm and axis
    gripper: Tensor  # [B, 2, 2] gripper (closed, open) logits per arm
    collision: Tensor  # [B, 2, 2] ignore_collisions (no, yes) logits per arm
    fine: Tensor | None = None  # [B, 2, F, F, F] refine-stage logits over the window's sub-voxel cells
    fine_origin: Tensor | None = None  # [B, 2, 3] int64 grid coordinates of the window's first corner
    fine_factor: int = 1  # cells per voxel and axis of `fine` (F = refine_window * fine_factor)
    peak: Tensor | None = None  # [B, 2, 3] int64 each arm's argmax voxel at inference (where the heads
    # read); None in training
    in_place: Tensor | None = None  # [B, 2, 2] (moves, changes its gripper in place) logits per arm
    # (`PolicyConfig.in_place_head`); None without the head


def pose_features(pos: Tensor, quat: Tensor, bounds: tuple[float, ...]) -> Tensor:
    """Per-arm pose features [..., 9] of end-effector positions [..., 3] (world, metres) and quaternions
    [..., 4] (xyzw): the position scaled to [-1, 1] inside ``bounds`` and the first two columns of the
    rotation matrix (the continuous 6D rotation; a quaternion's sign is ambiguous)."""
    b = torch.as_tensor(bounds, dtype=pos.dtype, device=pos.device)
    lo, hi = b[:3], b[3:]
    scaled = 2.0 * (pos - lo) / (hi - lo) - 1.0
    x, y, z, w = torch.unbind(quat / quat.norm(dim=-1, keepdim=True), dim=-1)
    col0 = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], -1)
    col1 = torch.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], -1)
    return torch.cat([scaled, col0, col1], -1)


class _Attention(nn.Module):
    """Pre-norm multi-head attention of x [B, N, Dq] over context [B, M, Dc] (context = x if None)."""

    def __init__(self, dim: int, context_dim: int | None, heads: int, dim_head: int, dropout: float):
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dropout = heads, dropout
        self.norm = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(context_dim) if context_dim is not None else None
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_kv = nn.Linear(context_dim or dim, 2 * inner, bias=False)
        self.to_out = nn.Linear(inner, dim)

    def forward(self, x: Tensor, context: Tensor | None = None, key_mask: Tensor | None = None) -> Tensor:
        # x: [B, N, Dq], context: [B, M, Dc], key_mask: [B, M] bool, True = attend -> [B, N, Dq]
        x = self.norm(x)
        context = x if self.norm_context is None else self.norm_context(context)
        b, n, m, h = x.shape[0], x.shape[1], context.shape[1], self.heads
        q = self.to_q(x).view(b, n, h, -1).transpose(1, 2)
        k, v = self.to_kv(context).view(b, m, 2, h, -1).permute(2, 0, 3, 1, 4)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        return self.to_out(out.transpose(1, 2).reshape(b, n, -1))


class _FeedForward(nn.Module):
    """Pre-norm GEGLU feed-forward, as perceiver-pytorch's FeedForward: [B, N, D] -> [B, N, D]."""

    def __init__(self, dim: int, mult: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.w_in = nn.Linear(dim, 2 * mult * dim)
        self.w_out = nn.Linear(mult * dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        a, gate = self.w_in(self.norm(x)).chunk(2, dim=-1)
        return self.w_out(a * F.gelu(gate))


class _SelfBlock(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        d = cfg.latent_dim
        self.attn = _Attention(d, None, cfg.latent_heads, cfg.latent_dim_head, cfg.attn_dropout)
        self.ff = _FeedForward(d, cfg.ff_mult)

    def forward(self, x: Tensor) -> Tensor:  # [B, N, D] -> [B, N, D]
        x = x + self.attn(x)
        return x + self.ff(x)


class BimanualPerceiver(nn.Module):
    """PerceiverIO bimanual policy: (features, language, proprio) -> PolicyOutput of per-arm logits."""

    def __init__(
        self,
        cfg: PolicyConfig,
        feature_channels: int,
        voxel_size: int,
        lang_dim: int,
    ) -> None:
        super().__init__()
        p = cfg.patch_size
        if voxel_size < p or voxel_size % p != 0:
            raise UserError(f"voxel_size: must be a positive multiple of patch_size={p}, got {voxel_size}")
        if cfg.num_latents < 2 or cfg.num_latents % NUM_ARMS != 0:
            raise UserError(f"num_latents: must be even (one half per arm), got {cfg.num_latents}")
        self.cfg, self.feature_channels, self.voxel_size, self.lang_dim = (
            cfg,
            feature_channels,
            voxel_size,
            lang_dim,
        )
        self.grid = voxel_size // p  # tokens per axis
        ic, d_in, d_lat, fd, R = (
            cfg.im_channels,
            2 * cfg.im_channels,
            cfg.latent_dim,
            cfg.final_dim,
            cfg.rotation_bins,
        )
        self.input_dim = d_in

        # Inputs: patch tokens + tiled proprio, language tokens prepended.
        self.patchify = nn.Conv3d(feature_channels, ic, p, stride=p)
        self.proprio_width = cfg.proprio_dim + (POSE_FEATURES if cfg.pose_proprio else 0)  # per arm
        self.proprio = nn.Linear(NUM_ARMS * self.proprio_width, ic)
        self.lang = nn.Linear(lang_dim, d_in)
        self.pos = nn.Parameter(torch.randn(self.grid**3, d_in) * cfg.pos_init_std)
        self.lang_pos = nn.Parameter(torch.randn(cfg.max_lang_tokens, d_in) * cfg.pos_init_std)

        if cfg.lang_film:  # pooled instruction -> (scale, shift) per feature channel; identity at init
            self.film = nn.Linear(lang_dim, 2 * feature_channels)
            nn.init.zeros_(self.film.weight)
            nn.init.zeros_(self.film.bias)

        if cfg.lang_voxels:  # word-to-voxel match (`language_voxel_logits`); zero at init via Q
            self.voxel_keys = nn.Conv3d(feature_channels, NUM_ARMS * cfg.lang_voxels, 1)
            self.word_keys = nn.Linear(lang_dim, NUM_ARMS * cfg.lang_voxels)
            nn.init.zeros_(self.word_keys.weight)
            nn.init.zeros_(self.word_keys.bias)

        if cfg.lang_contrast_column < 0 or (cfg.lang_contrast_column and not cfg.lang_contrast):
            raise UserError(
                f"policy: lang_contrast_column must be 0, or > 0 with lang_contrast > 0; got "
                f"{cfg.lang_contrast_column} with lang_contrast={cfg.lang_contrast}"
            )
        if cfg.lang_contrast:  # instruction-contrast match (`language_contrast_logits`); zero at init via Q
            keyed = COLUMN_CHANNELS if cfg.lang_contrast_column else feature_channels
            self.contrast_voxel_keys = nn.Conv3d(keyed, NUM_ARMS * cfg.lang_contrast, 1)
            self.contrast_word_keys = nn.Linear(lang_dim, NUM_ARMS * cfg.lang_contrast, bias=False)
            nn.init.zeros_(self.contrast_word_keys.weight)
        if cfg.lang_readout < 0:
            raise UserError(
                f"policy: lang_readout must be 0 (off) or a number of dims, got {cfg.lang_readout}"
            )
        if cfg.lang_readout:  # no bias and no affine: an instruction at the centre reads as exactly zero
            self.readout_words = nn.Sequential(
                nn.Linear(lang_dim, cfg.lang_readout, bias=False),
                nn.LayerNorm(cfg.lang_readout, elementwise_affine=False),
            )
        if cfg.lang_contrast or cfg.lang_readout:
            # saved with the weights, so evaluation centres as training did; the trainer sets it
            self.register_buffer("lang_centre", torch.zeros(lang_dim))

        # Perceiver core.
        self.latents = nn.Parameter(torch.randn(cfg.num_latents, d_lat) * cfg.latent_init_std)
        self.cross_attn = _Attention(d_lat, d_in, cfg.cross_heads, cfg.cross_dim_head, cfg.input_dropout)
        self.cross_ff = nn.ModuleList(_FeedForward(d_lat, cfg.ff_mult) for _ in range(NUM_ARMS))
        self.arm_layers = nn.ModuleList(
            nn.ModuleList(_SelfBlock(cfg) for _ in range(cfg.arm_self_attn_layers)) for _ in range(NUM_ARMS)
        )
        self.joint_layers = nn.ModuleList(_SelfBlock(cfg) for _ in range(cfg.joint_self_attn_layers))
        self.decoder = nn.ModuleList(
            _Attention(d_in, d_lat, cfg.cross_heads, cfg.cross_dim_head, cfg.decoder_dropout)
            for _ in range(NUM_ARMS)
        )

        # Full-resolution heads. `final` acts on cat(d0, up): split into its d0 part (computed once, shared by
        # the arms) and its up part (run on both arms stacked in the batch) -- the same conv, less work.
        k = cfg.final_kernel
        self.up = nn.ConvTranspose3d(d_in, fd, p, stride=p)
        self.final_feat = nn.Conv3d(feature_channels, fd, k, padding=k // 2)
        self.final_up = nn.Conv3d(fd, fd, k, padding=k // 2, bias=False)
        self.trans_head = nn.Conv3d(NUM_ARMS * fd, NUM_ARMS, k, padding=k // 2, groups=NUM_ARMS)  # per arm
        if cfg.arm_exclusion:
            self.exclusion = nn.Parameter(torch.full((NUM_ARMS,), EXCLUSION_INIT))
        if cfg.arm_conditioning:
            if cfg.arm_exclusion:  # exclusion would move the right arm's peak after the left arm read it
                raise UserError("policy: arm_conditioning and arm_exclusion cannot both be on")
            # offsets (3 channels, fractions of S) -> fd channels added to the left arm's pre-activation. Two
            # layers, not one: a linear map of (coords - target) would also hand the arm absolute coordinates.
            # The last layer starts at zero, so training starts from the unconditioned heads.
            self.condition = nn.Sequential(nn.Conv3d(3, fd, 1), nn.ReLU(inplace=True), nn.Conv3d(fd, fd, 1))
            nn.init.zeros_(self.condition[2].weight)
            nn.init.zeros_(self.condition[2].bias)
        if cfg.own_gripper:  # per arm (grouped): offsets from its own gripper -> fd channels, zero at init
            n = NUM_ARMS
            self.own = nn.Sequential(
                nn.Conv3d(3 * n, fd * n, 1, groups=n),
                nn.ReLU(inplace=True),
                nn.Conv3d(fd * n, fd * n, 1, groups=n),
            )
            nn.init.zeros_(self.own[2].weight)
            nn.init.zeros_(self.own[2].bias)
        if cfg.arm_conditioning or cfg.own_gripper:
            self.register_buffer("voxel_coords", voxel_coords(voxel_size), persistent=False)
        # every voxel has a grid corner at least half the (voxel-centre) diagonal away, so up to that
        # distance each arm kept at its peak leaves the other somewhere to go
        if cfg.refine_factor:
            if cfg.refine_factor < 1 or cfg.refine_window < 1 or cfg.refine_window % 2 == 0:
                raise UserError(
                    f"policy: refine_factor must be >= 0 and refine_window a positive odd number, got "
                    f"{cfg.refine_factor} and {cfg.refine_window}"
                )
            h = cfg.refine_hidden
            self.refine = nn.Sequential(  # cube of (d0, hidden, cell offset) -> one logit per cell
                nn.Conv3d(feature_channels + fd + 3, h, 3, padding=1),
                nn.LeakyReLU(0.02, inplace=True),
                nn.Conv3d(h, h, 3, padding=1),
                nn.LeakyReLU(0.02, inplace=True),
                nn.Conv3d(h, 1, 1, bias=False),  # a bias would shift every cell's logit alike
            )
            offsets = cell_offsets(cfg.refine_window, cfg.refine_factor)
            self.register_buffer("refine_offsets", offsets, persistent=False)
        if cfg.local_patch < 1 or cfg.local_patch % 2 == 0:
            raise UserError(f"local_patch: must be a positive odd number of voxels, got {cfg.local_patch}")
        flat = feature_channels + d_in + fd + d_lat + ic + cfg.lang_readout
        if cfg.in_place_head:  # the pools + the arm's hidden volume and d0 at its current voxel
            here = flat + fd + feature_channels
            self.in_place = nn.ModuleList(
                nn.Sequential(
                    nn.LayerNorm(here),
                    nn.Linear(here, cfg.mlp_dim),
                    nn.LeakyReLU(0.02, inplace=True),
                    nn.Linear(cfg.mlp_dim, 2),
                )
                for _ in range(NUM_ARMS)
            )
        if cfg.local_features:
            flat += feature_channels * cfg.local_patch**3 + fd
        # LayerNorm: the pools mix scales (std-1 latents, ReLU volumes); without it a large early step left
        # the plain-ReLU MLP dead and the gripper head at chance (measured at lr 3e-3).
        self.mlp = nn.ModuleList(
            nn.Sequential(
                nn.LayerNorm(flat),
                nn.Linear(flat, cfg.mlp_dim),
                nn.LeakyReLU(0.02, inplace=True),
                nn.Linear(cfg.mlp_dim, fd),
                nn.LeakyReLU(0.02, inplace=True),
                nn.Linear(fd, 3 * R + 2 + 2),
            )
            for _ in range(NUM_ARMS)
        )

    def _check(
        self, features: Tensor, lang_tokens: Tensor, lang_mask: Tensor, proprio: Tensor, voxels: Tensor | None
    ) -> None:
        S, C = self.voxel_size, self.feature_channels
        if features.dim() != 5 or features.shape[1] != C or tuple(features.shape[2:]) != (S, S, S):
            raise shape_error("BimanualPerceiver", "features", f"[B, {C}, {S}, {S}, {S}]", features)
        B = features.shape[0]
        L = lang_tokens.shape[1] if lang_tokens.dim() == 3 else -1
        if lang_tokens.dim() != 3 or lang_tokens.shape[0] != B or lang_tokens.shape[2] != self.lang_dim:
            raise shape_error("BimanualPerceiver", "lang_tokens", f"[{B}, L, {self.lang_dim}]", lang_tokens)
        if not 1 <= L <= self.cfg.max_lang_tokens:
            raise shape_error(
                "BimanualPerceiver",
                "lang_tokens",
                f"1 <= L <= max_lang_tokens={self.cfg.max_lang_tokens}",
                lang_tokens,
            )
        if tuple(lang_mask.shape) != (B, L) or lang_mask.dtype != torch.bool:
            raise ValueError(
                f"BimanualPerceiver: lang_mask must be bool [{B}, {L}], got {lang_mask.dtype} {list(lang_mask.shape)}"
            )
        if tuple(proprio.shape) != (B, NUM_ARMS, self.proprio_width):
            raise shape_error(
                "BimanualPerceiver", "proprio", f"[{B}, {NUM_ARMS}, {self.proprio_width}]", proprio
            )
        if self.cfg.lang_contrast_column and (voxels is None or tuple(voxels.shape) != (B, 10, S, S, S)):
            got = "none" if voxels is None else list(voxels.shape)
            raise ValueError(
                f"BimanualPerceiver: lang_contrast_column needs voxels [B, 10, S, S, S], got {got}"
            )

    def forward(
        self,
        features: Tensor,  # [B, C, S, S, S] encoder output d0
        lang_tokens: Tensor,  # [B, L, lang_dim]
        lang_mask: Tensor,  # [B, L] bool, True = real token
        proprio: Tensor,  # [B, 2, proprio_dim (+ POSE_FEATURES with pose_proprio, see pose_features)]
        trans_index: Tensor | None = None,  # [B, 2, 3] voxels read by local_features and (arm 0's)
        # arm_conditioning: the targets in training; None = the predicted peaks
        voxels: Tensor | None = None,  # [B, 10, S, S, S] the input grid; needed by lang_contrast_column
        own_position: Tensor | None = None,  # [B, 2, 3] each arm's end effector now, in continuous grid
        # coordinates (voxel i spans [i, i + 1)); needed by own_gripper and in_place_head
    ) -> PolicyOutput:
        self._check(features, lang_tokens, lang_mask, proprio, voxels)
        needs = self.cfg.own_gripper or self.cfg.in_place_head
        if needs and (own_position is None or own_position.shape != (features.shape[0], 2, 3)):
            got = "none" if own_position is None else list(own_position.shape)
            raise ValueError(
                f"BimanualPerceiver: own_gripper and in_place_head need own_position [B, 2, 3], got {got}"
            )
        cfg, B, S, g = self.cfg, features.shape[0], self.voxel_size, self.grid
        L, half, R = lang_tokens.shape[1], cfg.num_latents // NUM_ARMS, cfg.rotation_bins
        if cfg.lang_film:
            features = language_film(features, lang_tokens, lang_mask, self.film)

        # Input sequence [B, L + g^3, d_in].
        patches = F.relu(self.patchify(features)).flatten(2).transpose(1, 2)  # [B, g^3, ic]
        prop_vec = F.relu(self.proprio(proprio.flatten(1)))  # [B, ic]
        prop = prop_vec[:, None].expand(-1, patches.shape[1], -1)
        tokens = torch.cat([patches, prop], dim=-1) + self.pos  # [B, g^3, d_in]
        lang = self.lang(lang_tokens.to(tokens.dtype)) + self.lang_pos[:L]  # [B, L, d_in]
        inputs = torch.cat([lang, tokens], dim=1)
        key_mask = torch.cat([lang_mask, lang_mask.new_ones(B, tokens.shape[1])], dim=1)

        # Perceiver: cross-attend, per-arm halves, joint.
        x = self.latents.expand(B, -1, -1)
        x = x + self.cross_attn(x, inputs, key_mask)
        halves = []
        for a, h in enumerate(x.split(half, dim=1)):
            h = h + self.cross_ff[a](h)
            for block in self.arm_layers[a]:
                h = block(h)
            halves.append(h)
        x = torch.cat(halves, dim=1)
        for block in self.joint_layers:
            x = block(x)
        arm_latents = x.split(half, dim=1)  # 2 x [B, half, d_lat]

        # Decoder per arm: patch tokens query that arm's latents (no residual, as upstream).
        dec = torch.stack([self.decoder[a](tokens, arm_latents[a]) for a in range(NUM_ARMS)], 1)
        dec_vol = dec.transpose(2, 3).reshape(B * NUM_ARMS, self.input_dim, g, g, g)  # [2B, d_in, g, g, g]
        up = F.relu(self.up(dec_vol))  # [2B, fd, S, S, S], arms stacked in the batch (index b * 2 + arm)
        fd = up.shape[1]
        up_part = self.final_up(up).view(B, NUM_ARMS, fd, S, S, S)
        # [B, 2, fd, S, S, S], d0 part broadcast. Contiguous: the decoder's volume is a channels-last view,
        # which the convolutions pass on, and every later view of hid (the grouped trans_head, the pools,
        # the reads at voxels) would copy the whole volume again
        pre = (up_part + self.final_feat(features)[:, None]).contiguous()
        if cfg.own_gripper:
            pre = pre + self._own_offsets(own_position).to(pre.dtype)
        hid = F.relu(pre)
        words = 0.0
        if cfg.lang_voxels:
            words = language_voxel_logits(features, lang_tokens, lang_mask, self.voxel_keys, self.word_keys)
        if cfg.lang_contrast:
            keyed = column_colours(voxels, cfg.lang_contrast_column) if cfg.lang_contrast_column else features
            words = words + language_contrast_logits(
                keyed,
                lang_tokens,
                lang_mask,
                self.lang_centre,
                self.contrast_voxel_keys,
                self.contrast_word_keys,
            )
        if cfg.arm_conditioning:  # arm 0's logits do not depend on arm 1's hidden (grouped conv), so its peak
            # can be read before arm 1 is conditioned on it
            if trans_index is None:
                w, b = self.trans_head.weight[:1], self.trans_head.bias[:1]  # arm 0's group
                right = F.conv3d(hid[:, 0], w, b, padding=self.trans_head.padding)  # [B, 1, S, S, S]
                if cfg.lang_voxels or cfg.lang_contrast:
                    right = right + words[:, :1]
                lead = translation_argmax(right)[:, 0]
            else:
                lead = trans_index[:, 0]  # [B, 3]
            coords = self.voxel_coords
            offsets = coords - lead[:, :, None, None, None].to(coords.dtype) / S  # [B, 3, S, S, S]
            hid = torch.stack([hid[:, 0], F.relu(pre[:, 1] + self.condition(offsets).to(pre.dtype))], 1)
        trans = self.trans_head(hid.reshape(B, NUM_ARMS * fd, S, S, S)) + words  # [B, 2, S, S, S]
        if cfg.arm_exclusion:
            trans = exclude_other_arm(trans, self.exclusion)
        peak = None
        if trans_index is None or cfg.refine_factor:
            peak = translation_argmax(trans.detach())
        fine = origin = None
        if cfg.refine_factor:
            centre = peak if trans_index is None else refine_centre(peak, trans_index, cfg.refine_window)
            origin = centre - cfg.refine_window // 2
            fine = self._refine(features, hid, centre)

        # Full-resolution pools as max over one flattened dim: its backward scatters to the argmax, where
        # amax's compares the whole volume with the result (~2x the time of the pools at 50^3).
        parts = [
            features.flatten(2).max(dim=-1).values[:, None].expand(-1, NUM_ARMS, -1),  # [B, 2, C]
            dec.amax(dim=2),  # [B, 2, d_in]
            hid.flatten(3).max(dim=-1).values,  # [B, 2, fd]
            torch.stack([h.amax(dim=1) for h in arm_latents], 1),  # [B, 2, d_lat]
            prop_vec[:, None].expand(-1, NUM_ARMS, -1),  # [B, 2, ic]
        ]
        pools = list(parts)
        if cfg.local_features:
            idx = peak if trans_index is None else trans_index
            at_d0 = local_cubes(features, idx, cfg.local_patch).flatten(2)  # [B, 2, C k^3]
            parts += [_at_voxels(hid, idx), at_d0]  # [B, 2, fd], [B, 2, C k^3]
        if cfg.lang_readout:
            centre = self.lang_centre.to(lang_tokens.dtype)
            centred = mean_tokens(lang_tokens, lang_mask) - centre  # [B, lang_dim]
            words_read = self.readout_words(centred.to(hid.dtype))[:, None].expand(-1, NUM_ARMS, -1)
            parts.append(words_read)
            pools.append(words_read)
        pooled = torch.cat(parts, dim=-1)
        in_place = None
        if cfg.in_place_head:
            here = own_position.detach().floor().long().clamp(0, S - 1)  # [B, 2, 3] the arms' voxels now
            reads = torch.cat([*pools, _at_voxels(hid, here), local_cubes(features, here, 1).flatten(2)], -1)
            in_place = torch.stack([self.in_place[a](reads[:, a]) for a in range(NUM_ARMS)], 1)  # [B, 2, 2]
        heads = torch.stack([self.mlp[a](pooled[:, a]) for a in range(NUM_ARMS)], 1)  # [B, 2, 3R + 4]
        return PolicyOutput(
            trans=trans,
            rot=heads[..., : 3 * R].reshape(B, NUM_ARMS, 3, R),
            gripper=heads[..., 3 * R : 3 * R + 2],
            collision=heads[..., 3 * R + 2 :],
            fine=fine,
            fine_origin=origin,
            fine_factor=max(cfg.refine_factor, 1),
            peak=peak if trans_index is None else None,
            in_place=in_place,
        )

    def _own_offsets(self, own_position: Tensor) -> Tensor:  # [B, 2, 3] -> [B, 2, fd, S, S, S]
        """`own_gripper`'s term: per arm, a learned function of every voxel centre's offset from that arm's
        end effector (in fractions of S, as arm_conditioning's offsets)."""
        B, S = own_position.shape[0], self.voxel_size
        centres = self.voxel_coords + 0.5 / S  # [3, S, S, S]
        here = own_position.to(centres.dtype) / S  # [B, 2, 3]
        offsets = centres[None, None] - here[..., None, None, None]  # [B, 2, 3, S, S, S]
        return self.own(offsets.flatten(1, 2)).view(B, NUM_ARMS, -1, S, S, S)

    def _refine(self, features: Tensor, hid: Tensor, centre: Tensor) -> Tensor:
        """Refine-stage logits [B, 2, F, F, F] in the cube around each arm's voxel ``centre`` [B, 2, 3]."""
        k, f = self.cfg.refine_window, self.cfg.refine_factor
        B = features.shape[0]
        cube = torch.cat(
            [local_cubes(features, centre, k), local_cubes(hid, centre, k)], 2
        )  # [B, 2, C+fd, k^3]
        x = cube.flatten(0, 1)  # [2B, C + fd, k, k, k]
        if f > 1:
            x = F.interpolate(x, scale_factor=f, mode="trilinear", align_corners=False)
        x = torch.cat([x, self.refine_offsets.to(x.dtype).expand(x.shape[0], -1, -1, -1, -1)], 1)
        return self.refine(x).view(B, NUM_ARMS, k * f, k * f, k * f)


def _at_voxels(hid: Tensor, idx: Tensor) -> Tensor:  # [B, 2, fd, S, S, S], [B, 2, 3] -> [B, 2, fd]
    """Each arm's hidden volume at its voxel ``idx``."""
    flat = ravel_voxel(idx, hid.shape[-1])[:, :, None, None].expand(-1, -1, hid.shape[2], 1)
    return hid.flatten(3).gather(3, flat)[..., 0]


def exclude_other_arm(trans: Tensor, weight: Tensor) -> Tensor:
    """trans [B, 2, S, S, S] minus weight [2] (per arm) times the *other* arm's heatmap: its softmax over the
    grid, detached (each arm's loss moves its own logits only) and divided by its peak, so the penalty at
    the other arm's most likely voxel is the weight, whatever the heatmap's spread."""
    p = torch.softmax(trans.detach().flatten(2), dim=-1)
    p = p / p.amax(dim=-1, keepdim=True)
    return trans - weight.view(1, NUM_ARMS, 1, 1, 1) * p.flip(1).view_as(trans)


def local_cubes(volume: Tensor, idx: Tensor, k: int) -> Tensor:
    """The k^3 cube of ``volume`` [B, C, S, S, S] (shared by the arms) or [B, 2, C, S, S, S] (one per arm)
    centred on each arm's voxel ``idx`` [B, 2, 3] (x, y, z) -> [B, 2, C, k, k, k]; voxels beyond the grid
    read as zeros. One gather from the unpadded volume (no host sync, no padded copy of the volume): the
    same path serves k = 1, the voxel alone."""
    B, C, S = volume.shape[0], volume.shape[-4], volume.shape[-1]
    off = torch.arange(k, device=idx.device) - k // 2
    ox, oy, oz = torch.meshgrid(off, off, off, indexing="ij")  # x-major, as the cube's layout
    pos = idx[..., None, :] + torch.stack([ox.flatten(), oy.flatten(), oz.flatten()], -1)  # [B, 2, k^3, 3]
    inside = ((pos >= 0) & (pos < S)).all(-1)  # [B, 2, k^3]
    pos = pos.clamp(0, S - 1)
    flat = ravel_voxel(pos, S)  # [B, 2, k^3]
    per_arm = volume.dim() == 6
    src = volume.flatten(3) if per_arm else volume.flatten(2)[:, None].expand(-1, NUM_ARMS, -1, -1)
    out = src.gather(3, flat[:, :, None, :].expand(-1, -1, C, -1))  # [B, 2, C, k^3]
    out = out * inside[:, :, None, :].to(out.dtype)
    return out.view(B, NUM_ARMS, C, k, k, k)


def voxel_coords(size: int) -> Tensor:
    """[3, S, S, S]: each voxel's (x, y, z) index divided by S, so offsets between voxels lie in (-1, 1)."""
    axis = torch.arange(size, dtype=torch.float32) / size
    return torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"))


def cell_offsets(window: int, factor: int) -> Tensor:
    """[3, F, F, F] (F = window * factor): each refine cell's centre relative to the window's centre voxel's
    centre, in voxels divided by max(window // 2, 1) (+-1 at the border voxels' centres)."""
    n = window * factor
    axis = (torch.arange(n, dtype=torch.float32) + 0.5) / factor - window / 2
    axis = axis / max(window // 2, 1)
    return torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"))


def refine_centre(peak: Tensor, target: Tensor, window: int) -> Tensor:
    """The voxel [B, 2, 3] a training step's refine window is centred on: the coarse ``peak``, moved per
    axis just far enough towards the ``target`` voxel that the window holds it. Near peaks give the crops
    inference sees; far ones (early in training) put the target at the window's side facing the peak,
    not always at its centre, which would teach the stage that the centre is right."""
    r = window // 2
    return target + (peak - target).clamp(-r, r)


def translation_coords(out: PolicyOutput) -> Tensor:  # -> [B, 2, 3] float grid coordinates
    """Each arm's decoded target in continuous grid coordinates (voxel i spans [i, i + 1)): the centre of
    the refine stage's best cell when it is on, else of the peak's voxel."""
    if out.fine is not None:
        cell = translation_argmax(out.fine).float()
        return out.fine_origin.float() + (cell + 0.5) / out.fine_factor
    peak = translation_argmax(out.trans) if out.peak is None else out.peak
    return peak.float() + 0.5


def ravel_voxel(idx: Tensor, size: int) -> Tensor:  # idx: [..., 3] (x, y, z) -> [...] flat x*S*S + y*S + z
    """Flat index of voxel (x, y, z) in a flattened [S, S, S] grid (the layout of ``volume.flatten``)."""
    return (idx[..., 0] * size + idx[..., 1]) * size + idx[..., 2]


def unravel_voxel(flat: Tensor, size: int) -> Tensor:  # flat: [...] -> [..., 3] int64 (x, y, z)
    """Inverse of ``ravel_voxel``."""
    return torch.stack([flat // (size * size), (flat // size) % size, flat % size], dim=-1)


def language_film(
    features: Tensor,  # [B, C, S, S, S] voxel features
    lang_tokens: Tensor,  # [B, L, lang_dim]
    lang_mask: Tensor,  # [B, L] bool, True = real token
    film: nn.Linear,  # lang_dim -> 2 C: (scale, shift)
) -> Tensor:
    """features * (1 + scale) + shift, per channel, from the mean of the instruction's real tokens."""
    pooled = mean_tokens(lang_tokens, lang_mask)  # [B, lang_dim]
    scale, shift = film(pooled.to(features.dtype)).chunk(2, dim=-1)  # 2 x [B, C]
    return features * (1.0 + scale[:, :, None, None, None]) + shift[:, :, None, None, None]


def language_voxel_logits(
    features: Tensor,  # [B, C, S, S, S] voxel features
    lang_tokens: Tensor,  # [B, L, lang_dim]
    lang_mask: Tensor,  # [B, L] bool, True = real token
    voxel_keys: nn.Conv3d,  # C -> 2 K (1x1x1)
    word_keys: nn.Linear,  # lang_dim -> 2 K
) -> Tensor:
    """[B, 2, S, S, S]: per arm and voxel, the best match over the real tokens of <P f(v), Q t> / sqrt(K)."""
    B, S = features.shape[0], features.shape[-1]
    last = int(lang_mask.any(0).nonzero().max()) + 1  # padding after it is masked anyway: skip its work
    lang_tokens, lang_mask = lang_tokens[:, :last], lang_mask[:, :last]
    v = voxel_keys(features).view(B, NUM_ARMS, -1, S**3)  # [B, 2, K, S^3]
    w = word_keys(lang_tokens.to(features.dtype)).view(B, lang_tokens.shape[1], NUM_ARMS, -1)  # [B, L, 2, K]
    match = torch.einsum("blak,baks->bals", w, v) / math.sqrt(v.shape[2])  # [B, 2, L, S^3]
    match = match.masked_fill(~lang_mask[:, None, :, None], float("-inf"))
    return match.amax(dim=2).view(B, NUM_ARMS, S, S, S)


def mean_tokens(lang_tokens: Tensor, lang_mask: Tensor) -> Tensor:  # [B, L, D], [B, L] -> [B, D]
    """Mean of each instruction's real token features (padding excluded)."""
    m = lang_mask[..., None].to(lang_tokens.dtype)
    return (lang_tokens * m).sum(1) / m.sum(1).clamp_min(1.0)


COLUMN_CHANNELS = 4  # column_colours: mean RGB of the occupied voxels, occupied fraction


def column_colours(voxels: Tensor, down: int) -> Tensor:  # [B, 10, S, S, S] -> [B, 4, S, S, S]
    """Per voxel, over a 3 x 3 column from `down` voxels below it up to itself (z is the last axis; the
    grid's edges count as empty): the mean RGB of the occupied voxels (0 where none is) and the fraction
    occupied. Channels of mgpp.geometry.voxel's grid: 3-5 mean RGB, 9 occupancy."""
    occ = voxels[:, 9:10]
    summed = F.pad(torch.cat([voxels[:, 3:6] * occ, occ], 1), (down, 0, 1, 1, 1, 1))
    window = 9 * (down + 1)
    col = F.avg_pool3d(summed, (3, 3, down + 1), stride=1) * window  # sums over the column
    return torch.cat([col[:, :3] / col[:, 3:].clamp_min(1.0), col[:, 3:] / window], 1)


def language_contrast_logits(
    features: Tensor,  # [B, C, S, S, S] voxel features
    lang_tokens: Tensor,  # [B, L, lang_dim]
    lang_mask: Tensor,  # [B, L] bool, True = real token
    centre: Tensor,  # [lang_dim] mean of `mean_tokens` over the training instructions
    voxel_keys: nn.Conv3d,  # C -> 2 K (1x1x1)
    word_keys: nn.Linear,  # lang_dim -> 2 K, no bias (a bias would be the instruction-independent part)
) -> Tensor:
    """[B, 2, S, S, S]: per arm and voxel, <P f(v), Q (m - centre)> / sqrt(K), m the instruction's mean
    token: zero for an instruction at the centre, and the same prior for no two instructions."""
    B, S = features.shape[0], features.shape[-1]
    d = mean_tokens(lang_tokens, lang_mask).to(features.dtype) - centre.to(features.dtype)  # [B, lang_dim]
    v = voxel_keys(features).view(B, NUM_ARMS, -1, S**3)  # [B, 2, K, S^3]
    w = word_keys(d).view(B, NUM_ARMS, -1)  # [B, 2, K]
    return (torch.einsum("bak,baks->bas", w, v) / math.sqrt(v.shape[2])).view(B, NUM_ARMS, S, S, S)


def translation_argmax(trans: Tensor) -> Tensor:  # trans: [B, 2, S, S, S] -> [B, 2, 3] int64 (x, y, z)
    """Voxel index (x, y, z) of each arm's heatmap peak, in the grid layout [b, arm, x, y, z]."""
    if trans.dim() != 5 or not trans.shape[2] == trans.shape[3] == trans.shape[4]:
        raise shape_error("translation_argmax", "trans", "[B, 2, S, S, S]", trans)
    return unravel_voxel(trans.flatten(2).argmax(dim=-1), trans.shape[-1])  # flat [B, 2] -> [B, 2, 3]


def _check_target(out: PolicyOutput, target: dict) -> None:
    B, A, S, R = out.trans.shape[0], out.trans.shape[1], out.trans.shape[-1], out.rot.shape[-1]
    spec = {
        "trans_index": ((B, A, 3), S),
        "rot_bins": ((B, A, 3), R),
        "gripper_open": ((B, A), 2),
        "ignore_collisions": ((B, A), 2),
    }
    for key, (shape, n) in spec.items():
        if key not in target:
            raise ValueError(f"target: missing {key!r} (have {sorted(target)})")
        t = target[key]
        if tuple(t.shape) != shape or t.dtype != torch.int64:
            raise ValueError(f"target[{key!r}]: expected int64 {list(shape)}, got {t.dtype} {list(t.shape)}")
        if t.numel() and (int(t.min()) < 0 or int(t.max()) >= n):
            raise ValueError(
                f"target[{key!r}]: values must lie in 0..{n - 1}, got {int(t.min())}..{int(t.max())}"
            )
    if out.in_place is not None:
        t = target.get("in_place")
        if t is None or tuple(t.shape) != (B, A) or t.dtype != torch.int64:
            got = "missing" if t is None else f"{t.dtype} {list(t.shape)}"
            raise ValueError(
                f"target['in_place']: expected int64 [{B}, {A}] (in_place_head is on), got {got}"
            )
    if out.fine is not None:
        if "trans_coord" not in target:
            raise ValueError("target: missing 'trans_coord' (the refine stage is on)")
        tc = target["trans_coord"]
        if tuple(tc.shape) != (B, A, 3) or not tc.is_floating_point():
            raise ValueError(
                f"target['trans_coord']: expected float [{B}, {A}, 3], got {tc.dtype} {list(tc.shape)}"
            )
        if not bool((tc.float().floor().long() == target["trans_index"]).all()):
            raise ValueError("target['trans_coord']: must lie in the voxels of target['trans_index']")


def gaussian_voxel_target(index: Tensor, size: int, sigma: float) -> Tensor:
    """Soft translation target [..., S, S, S] (sums to 1) around voxels ``index`` [..., 3]: a separable
    Gaussian of std ``sigma`` voxels, cut at the grid's border; sigma 0 = the one-hot target."""
    grid = torch.arange(size, device=index.device, dtype=torch.float32)
    if sigma > 0:
        w = torch.exp(-0.5 * ((grid - index[..., None].float()) / sigma) ** 2)  # [..., 3, S]
    else:
        w = (grid == index[..., None]).float()
    w = w / w.sum(-1, keepdim=True)
    return w[..., 0, :, None, None] * w[..., 1, None, :, None] * w[..., 2, None, None, :]


def policy_losses(
    out: PolicyOutput, target: dict, trans_sigma: float = 0.0
) -> tuple[Tensor, dict[str, float]]:
    """L_BC: per-arm cross-entropies (translation over S^3, 3 rotation axes, gripper, collision).

    target: trans_index [B, 2, 3], rot_bins [B, 2, 3], gripper_open [B, 2], ignore_collisions [B, 2], all
    int64. Each term is summed over arms (and rotation axes) and averaged over the batch; the loss is their
    sum. With ``trans_sigma`` > 0 the translation term is the cross-entropy against
    `gaussian_voxel_target` instead of the one-hot voxel (its floor is then that target's entropy, not 0).
    With ``out.in_place`` (`PolicyConfig.in_place_head`), loss_in_place is its cross-entropy against
    target["in_place"] [B, 2] int64 (1: the arm changes its gripper where it is).
    With a refine stage (``out.fine``) a fifth term, loss_refine, is the cross-entropy over the window's
    cells against the cell holding target["trans_coord"] [B, 2, 3] (continuous grid coordinates).
    info: the terms, `loss_bc`, and accuracies (trans_acc: exact voxel of the coarse peak; refine_acc: of
    the refined target; rot_acc: per axis bin; rot_acc_all: all three axes right; grip_acc, coll_acc),
    averaged over batch and arms.
    """
    _check_target(out, target)
    B, S = out.trans.shape[0], out.trans.shape[-1]
    ti, rb = target["trans_index"], target["rot_bins"]
    grip, coll = target["gripper_open"], target["ignore_collisions"]
    flat_t = ravel_voxel(ti, S)  # [B, 2]

    def ce(logits: Tensor, labels: Tensor) -> Tensor:  # logits [..., K], labels [...] -> batch mean of sums
        nll = F.cross_entropy(logits.flatten(0, -2), labels.flatten(), reduction="none")
        return nll.view(B, -1).sum(1).mean()

    if trans_sigma > 0:
        soft = gaussian_voxel_target(ti, S, trans_sigma).flatten(2)  # [B, 2, S^3]
        loss_trans = -(soft * F.log_softmax(out.trans.flatten(2), dim=-1)).sum(-1).sum(1).mean()
    else:
        loss_trans = ce(out.trans.flatten(2), flat_t)
    terms = {
        "loss_trans": loss_trans,
        "loss_rot": ce(out.rot, rb),
        "loss_grip": ce(out.gripper, grip),
        "loss_coll": ce(out.collision, coll),
    }
    if out.in_place is not None:
        terms["loss_in_place"] = ce(out.in_place, target["in_place"])
    if out.fine is not None:
        n = out.fine.shape[-1]
        # float32 whatever the logits' dtype: fp16 / bf16 grid coordinates lose the sub-voxel position
        rel = (target["trans_coord"].float() - out.fine_origin) * out.fine_factor  # in cells
        cell = rel.floor().long()  # inside the window by construction (refine_centre, _check_target)
        flat_f = cell[..., 0] * (n * n) + cell[..., 1] * n + cell[..., 2]
        terms["loss_refine"] = ce(out.fine.flatten(2), flat_f)
    loss = sum(terms.values())
    with torch.no_grad():
        rot_ok = out.rot.argmax(-1) == rb  # [B, 2, 3]
        info = {k: float(v.detach()) for k, v in terms.items()}
        info["loss_bc"] = float(loss.detach())
        info["trans_acc"] = float((out.trans.flatten(2).argmax(-1) == flat_t).float().mean())
        info["rot_acc"] = float(rot_ok.float().mean())
        info["rot_acc_all"] = float(rot_ok.all(-1).float().mean())
        info["grip_acc"] = float((out.gripper.argmax(-1) == grip).float().mean())
        info["coll_acc"] = float((out.collision.argmax(-1) == coll).float().mean())
        if out.in_place is not None:
            info["in_place_acc"] = float((out.in_place.argmax(-1) == target["in_place"]).float().mean())
        if out.fine is not None:  # the refined target's voxel is the expert's (trans_acc: the coarse peak's)
            info["refine_acc"] = float((translation_coords(out).floor().long() == ti).all(-1).float().mean())
    return loss, info
