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

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mgpp.errors import UserError
from mgpp.models._checks import shape_error
from mgpp.models.language_match import COLUMN_CHANNELS, column_colours, language_contrast_logits
from mgpp.models.perceiver import Attention, FeedForward, SelfBlock
from mgpp.models.policy_output import PolicyOutput, ravel_voxel, translation_argmax

NUM_ARMS = 2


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
    local_features: bool = True  # the rotation/gripper/collision MLP also reads the arm's voxel of the final
    # volume and of d0: the target voxel in training, the predicted one at inference (RVT-2's local
    # read-out). Pools alone do not say *where* the arm goes, and the grasp's yaw and gripper depend on it.
    # On in every release (docs/experiments.md, run A on); off = PerAct2's pools alone
    arm_conditioning: bool = False  # the left arm's hidden volume (its translation head, and through the
    # pools its rotation/gripper MLP) also reads a learned function of each voxel's offset from the right
    # arm's target: the expert's in training, the right arm's decoded voxel at inference. A relation
    # between the two targets that independent heads do not learn (which of two named buttons is whose);
    # dual_push_buttons 1/25 -> 5/25 closed loop on dev seeds (run R). Zero-initialised last layer
    language_match: str = "none"  # none | features | column: each arm's translation logits gain the
    # instruction match of `mgpp.models.language_match` on the encoder's features or on the colours in
    # the column under each voxel. Without it no policy here read the instruction (runs AN-AR); with
    # "column" dual_push_buttons went from 26% to 80% and 88% on dev seeds (run AS)
    language_match_dims: int = 16  # K, the match's projection width (with language_match)
    column_depth: int = 8  # with language_match "column": voxels below v the column reaches
    in_place_head: bool = False  # a per-arm head says whether the arm changes its gripper where it is
    # now (its target within one voxel of its current voxel and the gripper flipped: a close at a handle);
    # it reads the pools and the arm's *current* voxel, the same input in training and at inference. The
    # decoder then keeps that arm's pose (`mgpp.models.decoding`). lift_tray at 50 demos: 48% and 52%
    # against 36% and 0% without (dev seeds, runs CA/CA1 against BI/BI1)

    def __post_init__(self) -> None:
        if self.language_match not in LANGUAGE_MATCHES:
            raise UserError(
                f"policy.language_match: {self.language_match!r}; choose one of {', '.join(LANGUAGE_MATCHES)}"
            )
        for name in ("language_match_dims", "column_depth"):
            if getattr(self, name) < 1:
                raise UserError(f"policy.{name}: must be >= 1, got {getattr(self, name)}")


LANGUAGE_MATCHES = ("none", "features", "column")


class BimanualPerceiver(nn.Module):
    """PerceiverIO bimanual policy: (features, language, proprio) -> PolicyOutput of per-arm logits."""

    def __init__(self, cfg: PolicyConfig, feature_channels: int, voxel_size: int, lang_dim: int) -> None:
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
        self.proprio_width = cfg.proprio_dim  # per arm
        self.proprio = nn.Linear(NUM_ARMS * self.proprio_width, ic)
        self.lang = nn.Linear(lang_dim, d_in)
        self.pos = nn.Parameter(torch.randn(self.grid**3, d_in) * cfg.pos_init_std)
        self.lang_pos = nn.Parameter(torch.randn(cfg.max_lang_tokens, d_in) * cfg.pos_init_std)
        if cfg.language_match != "none":  # zero at init via Q: training starts from the plain policy
            keyed = COLUMN_CHANNELS if cfg.language_match == "column" else feature_channels
            K = cfg.language_match_dims
            self.contrast_voxel_keys = nn.Conv3d(keyed, NUM_ARMS * K, 1)
            self.contrast_word_keys = nn.Linear(lang_dim, NUM_ARMS * K, bias=False)
            nn.init.zeros_(self.contrast_word_keys.weight)
            # saved with the weights, so evaluation centres as training did; the trainer sets it
            self.register_buffer("lang_centre", torch.zeros(lang_dim))

        # Perceiver core.
        heads, dh = cfg.latent_heads, cfg.latent_dim_head
        self.latents = nn.Parameter(torch.randn(cfg.num_latents, d_lat) * cfg.latent_init_std)
        self.cross_attn = Attention(d_lat, d_in, cfg.cross_heads, cfg.cross_dim_head, cfg.input_dropout)
        self.cross_ff = nn.ModuleList(FeedForward(d_lat, cfg.ff_mult) for _ in range(NUM_ARMS))
        self.arm_layers = nn.ModuleList(
            nn.ModuleList(
                SelfBlock(d_lat, heads, dh, cfg.attn_dropout, cfg.ff_mult)
                for _ in range(cfg.arm_self_attn_layers)
            )
            for _ in range(NUM_ARMS)
        )
        self.joint_layers = nn.ModuleList(
            SelfBlock(d_lat, heads, dh, cfg.attn_dropout, cfg.ff_mult)
            for _ in range(cfg.joint_self_attn_layers)
        )
        self.decoder = nn.ModuleList(
            Attention(d_in, d_lat, cfg.cross_heads, cfg.cross_dim_head, cfg.decoder_dropout)
            for _ in range(NUM_ARMS)
        )

        # Full-resolution heads. `final` acts on cat(d0, up): split into its d0 part (computed once, shared by
        # the arms) and its up part (run on both arms stacked in the batch) -- the same conv, less work.
        k = cfg.final_kernel
        self.up = nn.ConvTranspose3d(d_in, fd, p, stride=p)
        self.final_feat = nn.Conv3d(feature_channels, fd, k, padding=k // 2)
        self.final_up = nn.Conv3d(fd, fd, k, padding=k // 2, bias=False)
        self.trans_head = nn.Conv3d(NUM_ARMS * fd, NUM_ARMS, k, padding=k // 2, groups=NUM_ARMS)  # per arm
        if cfg.arm_conditioning:
            # offsets (3 channels, fractions of S) -> fd channels added to the left arm's pre-activation. Two
            # layers, not one: a linear map of (coords - target) would also hand the arm absolute coordinates.
            # The last layer starts at zero, so training starts from the unconditioned heads.
            self.condition = nn.Sequential(nn.Conv3d(3, fd, 1), nn.ReLU(inplace=True), nn.Conv3d(fd, fd, 1))
            nn.init.zeros_(self.condition[2].weight)
            nn.init.zeros_(self.condition[2].bias)
            self.register_buffer("voxel_coords", voxel_coords(voxel_size), persistent=False)
        flat = feature_channels + d_in + fd + d_lat + ic
        if cfg.in_place_head:  # the pools + the arm's hidden volume and d0 at its current voxel
            here = flat + fd + feature_channels
            self.in_place = nn.ModuleList(
                nn.Sequential(
                    nn.LayerNorm(here), nn.Linear(here, cfg.mlp_dim), nn.LeakyReLU(0.02, inplace=True),
                    nn.Linear(cfg.mlp_dim, 2),
                )
                for _ in range(NUM_ARMS)
            )  # fmt: skip
        if cfg.local_features:
            flat += feature_channels + fd
        # LayerNorm: the pools mix scales (std-1 latents, ReLU volumes); without it a large early step left
        # the plain-ReLU MLP dead and the gripper head at chance (measured at lr 3e-3).
        self.mlp = nn.ModuleList(
            nn.Sequential(
                nn.LayerNorm(flat), nn.Linear(flat, cfg.mlp_dim), nn.LeakyReLU(0.02, inplace=True),
                nn.Linear(cfg.mlp_dim, fd), nn.LeakyReLU(0.02, inplace=True), nn.Linear(fd, 3 * R + 2 + 2),
            )
            for _ in range(NUM_ARMS)
        )  # fmt: skip

    def _check(
        self, features: Tensor, lang_tokens: Tensor, lang_mask: Tensor, proprio: Tensor, voxels: Tensor | None,
        own_position: Tensor | None,
    ) -> None:  # fmt: skip
        S, C = self.voxel_size, self.feature_channels
        if features.dim() != 5 or features.shape[1] != C or tuple(features.shape[2:]) != (S, S, S):
            raise shape_error("BimanualPerceiver", "features", f"[B, {C}, {S}, {S}, {S}]", features)
        B = features.shape[0]
        L = lang_tokens.shape[1] if lang_tokens.dim() == 3 else -1
        if lang_tokens.dim() != 3 or lang_tokens.shape[0] != B or lang_tokens.shape[2] != self.lang_dim:
            raise shape_error("BimanualPerceiver", "lang_tokens", f"[{B}, L, {self.lang_dim}]", lang_tokens)
        if not 1 <= L <= self.cfg.max_lang_tokens:
            raise shape_error(
                "BimanualPerceiver", "lang_tokens", f"1 <= L <= max_lang_tokens={self.cfg.max_lang_tokens}",
                lang_tokens,
            )  # fmt: skip
        if tuple(lang_mask.shape) != (B, L) or lang_mask.dtype != torch.bool:
            raise ValueError(
                f"BimanualPerceiver: lang_mask must be bool [{B}, {L}], got {lang_mask.dtype} {list(lang_mask.shape)}"
            )
        if tuple(proprio.shape) != (B, NUM_ARMS, self.proprio_width):
            raise shape_error(
                "BimanualPerceiver", "proprio", f"[{B}, {NUM_ARMS}, {self.proprio_width}]", proprio
            )
        if self.cfg.language_match == "column" and (
            voxels is None or tuple(voxels.shape) != (B, 10, S, S, S)
        ):
            got = "none" if voxels is None else list(voxels.shape)
            raise ValueError(
                f"BimanualPerceiver: language_match 'column' needs voxels [B, 10, S, S, S], got {got}"
            )
        if self.cfg.in_place_head and (own_position is None or own_position.shape != (B, 2, 3)):
            got = "none" if own_position is None else list(own_position.shape)
            raise ValueError(f"BimanualPerceiver: in_place_head needs own_position [B, 2, 3], got {got}")

    def forward(
        self,
        features: Tensor,  # [B, C, S, S, S] encoder output d0
        lang_tokens: Tensor,  # [B, L, lang_dim]
        lang_mask: Tensor,  # [B, L] bool, True = real token
        proprio: Tensor,  # [B, 2, proprio_dim]
        trans_index: Tensor | None = None,  # [B, 2, 3] voxels read by local_features and (arm 0's)
        # arm_conditioning: the targets in training; None = the predicted peaks
        voxels: Tensor | None = None,  # [B, 10, S, S, S] the input grid; needed by language_match "column"
        own_position: Tensor | None = None,  # [B, 2, 3] each arm's end effector now, in continuous grid
        # coordinates (voxel i spans [i, i + 1)); needed by in_place_head
    ) -> PolicyOutput:
        self._check(features, lang_tokens, lang_mask, proprio, voxels, own_position)
        cfg, B, S, g = self.cfg, features.shape[0], self.voxel_size, self.grid
        L, half, R = lang_tokens.shape[1], cfg.num_latents // NUM_ARMS, cfg.rotation_bins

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
        hid = F.relu(pre)
        words = 0.0
        if cfg.language_match != "none":
            keyed = column_colours(voxels, cfg.column_depth) if cfg.language_match == "column" else features
            words = language_contrast_logits(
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
                if cfg.language_match != "none":
                    right = right + words[:, :1]
                lead = translation_argmax(right)[:, 0]
            else:
                lead = trans_index[:, 0]  # [B, 3]
            coords = self.voxel_coords
            offsets = coords - lead[:, :, None, None, None].to(coords.dtype) / S  # [B, 3, S, S, S]
            hid = torch.stack([hid[:, 0], F.relu(pre[:, 1] + self.condition(offsets).to(pre.dtype))], 1)
        trans = self.trans_head(hid.reshape(B, NUM_ARMS * fd, S, S, S)) + words  # [B, 2, S, S, S]
        peak = translation_argmax(trans.detach()) if trans_index is None else None

        # Full-resolution pools as max over one flattened dim: its backward scatters to the argmax, where
        # amax's compares the whole volume with the result (~2x the time of the pools at 50^3).
        pools = [
            features.flatten(2).max(dim=-1).values[:, None].expand(-1, NUM_ARMS, -1),  # [B, 2, C]
            dec.amax(dim=2),  # [B, 2, d_in]
            hid.flatten(3).max(dim=-1).values,  # [B, 2, fd]
            torch.stack([h.amax(dim=1) for h in arm_latents], 1),  # [B, 2, d_lat]
            prop_vec[:, None].expand(-1, NUM_ARMS, -1),  # [B, 2, ic]
        ]
        parts = list(pools)
        if cfg.local_features:
            idx = peak if trans_index is None else trans_index
            parts += [at_voxels(hid, idx), local_cubes(features, idx, 1).flatten(2)]  # [B, 2, fd], [B, 2, C]
        pooled = torch.cat(parts, dim=-1)
        in_place = None
        if cfg.in_place_head:
            here = own_position.detach().floor().long().clamp(0, S - 1)  # [B, 2, 3] the arms' voxels now
            reads = torch.cat([*pools, at_voxels(hid, here), local_cubes(features, here, 1).flatten(2)], -1)
            in_place = torch.stack([self.in_place[a](reads[:, a]) for a in range(NUM_ARMS)], 1)  # [B, 2, 2]
        heads = torch.stack([self.mlp[a](pooled[:, a]) for a in range(NUM_ARMS)], 1)  # [B, 2, 3R + 4]
        return PolicyOutput(
            trans=trans,
            rot=heads[..., : 3 * R].reshape(B, NUM_ARMS, 3, R),
            gripper=heads[..., 3 * R : 3 * R + 2],
            collision=heads[..., 3 * R + 2 :],
            peak=peak,
            in_place=in_place,
        )


def at_voxels(hid: Tensor, idx: Tensor) -> Tensor:  # [B, 2, fd, S, S, S], [B, 2, 3] -> [B, 2, fd]
    """Each arm's hidden volume at its voxel ``idx``."""
    flat = ravel_voxel(idx, hid.shape[-1])[:, :, None, None].expand(-1, -1, hid.shape[2], 1)
    return hid.flatten(3).gather(3, flat)[..., 0]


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
