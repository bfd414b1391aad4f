"""The agent: shared 3D encoder -> (PerceiverIO bimanual policy, Gaussian regressor -> world model -> renders).

LeRobot-style interface: `forward(batch, step) -> (loss, info)`; `act(v, batch)` scores actions, and a
`mgpp.models.decoding.Decoder` (`decoder(agent, batch) -> actions`, `decoder.reset()`) turns the scores
into executor actions. `batch` is what `mgpp.models.inputs.build_inputs` returns. What is on depends on the method
flag (`AgentConfig.method`, see `METHOD_SPECS`):

    voxels -> encoder f -> v ----------------------------------> policy -> L_BC
                           v -> regressor g -> theta_t -> render -> L_Recon (+ L_Task with logits)
                                                theta_t -> leader(a_s) -> follower(a_s, a_a) -> render -> L_Pred

The Gaussian branch reads the same v the policy reads, so the rendering losses shape the policy's
representation (upstream's only reached a 1x1 conv). World-model actions are the next keyframe's
(augmented, like every camera), split by the task's roles: leader = stabilizing arm.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mgpp.errors import UserError
from mgpp.geometry.cameras import invert_rigid
from mgpp.geometry.pointcloud import pixels_in_bounds
from mgpp.geometry.voxel import world_to_grid
from mgpp.models.configuration_mgpp import AgentConfig
from mgpp.models.encoder import VoxelEncoder3D
from mgpp.models.gaussians import GaussianRegressor, Gaussians, render_gaussians, select_anchor_index
from mgpp.models.losses import instance_loss, label_accuracy, photometric_loss
from mgpp.models.policy import BimanualPerceiver
from mgpp.models.policy_output import PolicyOutput, policy_losses
from mgpp.models.world_model import HierarchicalWorldModel, SingleWorldModel, arm_actions_by_role
from mgpp.seeding import step_seed
from mgpp.sim.types import ARMS

EVAL_SEED_OFFSET = 1_000_003  # generator stream for draws outside training steps (renders, eval)


def _nearest(x: Tensor, f: int) -> Tensor:  # [B, V, H, W] -> [B, V, H / f, W / f]
    """Nearest downsampling by the integer factor f: each f x f block's centre pixel (f = 1: x itself)."""
    return x[:, :, f // 2 :: f, f // 2 :: f]


def _view_layout(
    rgb: Tensor, labels: Tensor | None, K: Tensor, c2w: Tensor, resolution: int | None
) -> dict[str, Tensor | None]:
    """Stored views [B, V, ...] (uint8 rgb, int labels or None, K, camera-to-world) as the float tensors
    the renderer reads, average-pooled (labels: nearest) to ``resolution`` if that is smaller."""
    rgb, K, c2w = rgb.float() / 255.0, K.float(), c2w.float()
    labels = None if labels is None else labels.long()
    h = rgb.shape[2]
    if resolution is not None and resolution < h:
        if h % resolution:
            raise UserError(f"agent: render.resolution {resolution} must divide the image size {h}")
        f = h // resolution
        b, v = rgb.shape[:2]
        rgb = (
            F.avg_pool2d(rgb.flatten(0, 1).permute(0, 3, 1, 2), f)
            .permute(0, 2, 3, 1)
            .view(b, v, resolution, resolution, 3)
        )
        if labels is not None:
            labels = _nearest(labels, f)  # labels do not average
        K = K.clone()
        K[..., :2, :] /= f  # pixel-corner origin: scaling keeps centres at (u + 0.5) / f
    return {"rgb": rgb, "labels": labels, "viewmats": invert_rigid(c2w), "Ks": K, "c2w": c2w}


class MGPPAgent(nn.Module):
    def __init__(self, cfg: AgentConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.rank = 0  # data-parallel rank (set by the trainer): one draw stream per rank
        spec = cfg.spec
        torch.manual_seed(cfg.seed)  # the init is part of the config: same seed, same network
        feat = cfg.encoder.out_channels
        self.encoder = VoxelEncoder3D(cfg.encoder)
        S = cfg.inputs.voxel_size
        self.policy = BimanualPerceiver(cfg.policy, feat, S, cfg.lang_dim)
        self.regressor = (
            GaussianRegressor(cfg.gaussians, feat, cfg.num_classes if spec.instance_logits else 0)
            if spec.gaussians
            else None
        )
        bounds = cfg.inputs.bounds
        self.world_model: nn.Module | None = {
            "none": lambda: None,
            "single": lambda: SingleWorldModel(feat, cfg.deformation, bounds),
            "hierarchical": lambda: HierarchicalWorldModel(feat, cfg.deformation, bounds),
        }[spec.world_model]()
        side = cfg.render.learned_background
        self.background: nn.Parameter | None = None
        if spec.gaussians and side > 0:  # [cameras, 3, side, side] RGB, starts at the constant background
            self.background = nn.Parameter(
                torch.full((len(cfg.render.cameras), 3, side, side), float(cfg.render.background))
            )

    def _generator(self, step: int | None) -> torch.Generator:
        """Draws (anchors, supervision views) are a pure function of (seed, step, rank): resume is exact
        and data-parallel ranks do not all pick the same camera."""
        s = EVAL_SEED_OFFSET if step is None else int(step)
        return torch.Generator().manual_seed(step_seed(self.cfg.seed, s) ^ self.rank)

    def _views(self, batch: dict, generator: torch.Generator) -> Tensor:  # [B, V] camera indices
        cams = self.cfg.render.cameras
        missing = [c for c in cams if c not in batch["obs"]]
        if missing:
            raise UserError(
                f"agent: supervision camera(s) {missing} not in the batch (has {sorted(batch['obs'])})"
            )
        b, v = len(batch["instruction"]), min(self.cfg.render.views_per_step, len(cams))
        return torch.stack([torch.randperm(len(cams), generator=generator)[:v] for _ in range(b)])

    def target_views(self, frames: dict, views: Tensor) -> dict[str, Tensor]:
        """The supervision views ``views`` [B, V] (indices into render.cameras) of ``frames`` (a batch's
        ``obs`` or ``next_obs``) in the layout `render_views` reads: rgb [B,V,H,W,3] in [0, 1], labels
        [B,V,H,W], viewmats [B,V,4,4], Ks [B,V,3,3], c2w [B,V,4,4]; downsampled to render.resolution if
        it is smaller."""
        cams = self.cfg.render.cameras
        rows = torch.arange(views.shape[0])[:, None]

        def pick(key: str) -> Tensor:
            return torch.stack([frames[c][key] for c in cams], 1)[rows, views.to(frames[cams[0]][key].device)]

        view = _view_layout(
            pick("rgb"), pick("labels"), pick("intrinsics"), pick("extrinsics"), self.cfg.render.resolution
        )
        view["camera_index"] = views  # [B, V] into render.cameras: which learned background goes behind
        beyond = self.cfg.render.beyond_bounds
        if beyond != "score":  # the pixels whose depth lies beyond the scene bounds, where no Gaussian is
            depth = pick("depth")
            mask = pixels_in_bounds(
                depth.flatten(0, 1),
                pick("intrinsics").flatten(0, 1),
                pick("extrinsics").flatten(0, 1),
                self.cfg.inputs.bounds,
            ).view(depth.shape)  # [B, V, H, W] at the image size
            mask = _nearest(mask, depth.shape[2] // view["rgb"].shape[2])  # as the labels
            if beyond == "empty":  # scored against the background: render the bounds, leave the rest empty
                view["rgb"] = torch.where(mask[..., None], view["rgb"], float(self.cfg.render.background))
            else:  # "ignore": not scored at all
                view["in_bounds"] = mask
        return view

    def camera_view(self, frame: dict, camera: str | None = None) -> dict[str, Tensor | None]:
        """One camera of a batch (``batch["obs"][camera]``) in `target_views`' layout with V = 1, at the
        full image size (labels None when the frame has none): what pictures and metrics render into.
        Naming a supervision `camera` puts its learned background behind the Gaussians (if there is one)."""
        labels = frame["labels"][:, None] if "labels" in frame else None
        view = _view_layout(
            frame["rgb"][:, None], labels, frame["intrinsics"][:, None], frame["extrinsics"][:, None], None
        )
        if camera in self.cfg.render.cameras:
            view["camera_index"] = torch.full((len(frame["rgb"]), 1), self.cfg.render.cameras.index(camera))
        return view

    def render_views(self, g: Gaussians, t: dict[str, Tensor]) -> dict[str, Tensor]:
        """Render Gaussians into the views of `t` (`target_views` or `camera_view`): rgb [B,V,H,W,3] (+ logits)."""
        h, w = t["rgb"].shape[2:4]
        r = self.cfg.render
        bg_logits = None
        if g.logits is not None and "background" in self.cfg.classes:
            bg_logits = g.means.new_zeros(g.logits.shape[-1])
            bg_logits[self.cfg.classes["background"]] = r.background_logit
        learned = self.background is not None and t.get("camera_index") is not None
        out = render_gaussians(
            g,
            t["viewmats"],
            t["Ks"],
            w,
            h,
            background=0.0 if learned else r.background,
            background_logits=bg_logits,
            backend=r.backend,
            eps2d=r.eps2d,
        )
        if learned:  # composite the camera's learned background image behind the Gaussians
            idx = t["camera_index"].to(self.background.device)  # [B, V]
            # unclamped: a clamp has no gradient at its bounds, where the image starts (0: the dark background)
            bg = F.interpolate(self.background, size=(h, w), mode="bilinear", align_corners=False)
            bg = bg[idx].permute(0, 1, 3, 4, 2)  # [B, V, H, W, 3]
            out["rgb"] = out["rgb"] + (1 - out["alpha"]) * bg.to(out["rgb"].dtype)
        return out

    def encode(self, batch: dict) -> Tensor:  # [B, C, S, S, S]
        return self.encoder(batch["voxels"])

    def act(self, v: Tensor, batch: dict, trans_index: Tensor | None = None) -> PolicyOutput:
        # Training reads local features (and arm_conditioning's right-arm voxel) at the targets (teacher
        # forcing); inference at the predicted ones, or at ``trans_index`` [B, 2, 3] when given.
        target = batch.get("target") if self.training else None
        if trans_index is None and target is not None:
            trans_index = target["trans_index"]
        voxels = batch["voxels"] if self.cfg.policy.language_match == "column" else None
        own = None
        if self.cfg.policy.in_place_head:  # each arm's end effector now, in continuous grid coordinates
            pos = batch["pose"]["pos"]  # kept at >= fp32 under a bf16 autocast (a voxel is 1.4-2.7 cm)
            own = world_to_grid(
                pos.to(torch.promote_types(pos.dtype, v.dtype)),
                self.cfg.inputs.bounds,
                self.cfg.inputs.voxel_size,
            )
        return self.policy(
            v, batch["lang_tokens"], batch["lang_mask"], batch["proprio"], trans_index, voxels, own
        )

    def gaussians(self, v: Tensor, batch: dict, generator: torch.Generator | None = None) -> Gaussians:
        """Gaussians of the encoded scene ``v``; anchors drawn with ``generator`` (default: the stream for
        draws outside training steps, as `scene` uses)."""
        if generator is None:
            generator = self._generator(None)
        points = batch["anchor_points"]
        index = select_anchor_index(points, batch["anchor_valid"], self.cfg.gaussians.num_points, generator)
        index = index.to(points.device)

        def pick(x: Tensor) -> Tensor:  # [B, P, 3] -> [B, N, 3] at the drawn anchors
            return x.gather(1, index[..., None].expand(-1, -1, x.shape[-1]))

        colors = pick(batch["anchor_colors"]) if self.cfg.gaussians.anchor_colour else None
        return self.regressor(v, pick(points), self.cfg.inputs.bounds, colors)

    def predict_next(self, g: Gaussians, batch: dict) -> tuple[Gaussians | None, Gaussians]:
        """(leader or None, predicted next-keyframe Gaussians) under the batch's next-keyframe actions."""
        stab = torch.tensor([ARMS.index(a) for a in batch["stabilizing_arm"]], device=g.means.device)
        act = batch["action"]
        a_s, a_a = arm_actions_by_role(
            act["pos"], act["quat"], act["gripper_open"], stab, self.cfg.inputs.bounds
        )
        return self.world_model(g, a_s, a_a)

    # ---------------------------------------------------------------- training
    def forward(self, batch: dict, step: int = 0) -> tuple[Tensor, dict[str, float]]:
        """Total loss and scalar logs of one batch at training step ``step`` (warm-ups and draws use it)."""
        lc = self.cfg.loss
        v = self.encode(batch)
        loss, info = policy_losses(self.act(v, batch), batch["target"], lc.trans_sigma)
        if self.regressor is None:
            info["loss"] = float(loss.detach())
            return loss, info
        gen = self._generator(step)
        g = self.gaussians(v, batch, gen)
        views = self._views(batch, gen)
        cur = self.target_views(batch["obs"], views)
        rend = self.render_views(g, cur)
        l_recon = photometric_loss(rend["rgb"], cur["rgb"], cur.get("in_bounds"))
        loss = loss + lc.recon * l_recon
        info["loss_recon"] = float(l_recon.detach())
        if g.logits is not None:
            l_task = instance_loss(rend["logits"], cur["labels"])
            loss = loss + (lc.task if step >= lc.task_warmup_steps else 0.0) * l_task
            info["loss_task"] = float(l_task.detach())
            info["label_acc"] = label_accuracy(rend["logits"], cur["labels"])
        if self.world_model is not None and step >= lc.pred_warmup_steps:
            l_pred, pred_info = self._prediction_loss(g, batch, views, cur)
            loss = loss + lc.pred * l_pred
            info.update(pred_info)
        info["loss"] = float(loss.detach())
        return loss, info

    def _prediction_loss(
        self, g: Gaussians, batch: dict, views: Tensor, cur: dict[str, Tensor]
    ) -> tuple[Tensor, dict[str, float]]:
        lc = self.cfg.loss
        leader, nxt = self.predict_next(g, batch)
        t = self.target_views(batch["next_obs"], views)
        r = self.render_views(nxt, t)
        l_next = photometric_loss(r["rgb"], t["rgb"], t.get("in_bounds"))
        info = {"loss_pred_next": float(l_next.detach())}
        if nxt.logits is not None:
            l_lab = instance_loss(r["logits"], t["labels"])
            l_next = l_next + lc.pred_labels * l_lab
            info["loss_pred_labels"] = float(l_lab.detach())
        if leader is None:
            return l_next, {**info, "loss_pred": float(l_next.detach())}
        # The leader moves only what the stabilizing arm moves: score it where the acting arm is not,
        # in the next image and, for cameras that did not move (fixed ones), where it was before.
        acting = self.cfg.classes.get("acting_arm")
        mask = None
        if acting is not None:
            mask = t["labels"] != acting
            static = torch.isclose(cur["c2w"], t["c2w"], atol=1e-5).flatten(-2).all(-1)  # [B, V]
            mask &= ~((cur["labels"] == acting) & static[..., None, None])
        if t.get("in_bounds") is not None:
            mask = t["in_bounds"] if mask is None else mask & t["in_bounds"]
        rl = self.render_views(leader, t)
        l_leader = photometric_loss(rl["rgb"], t["rgb"], mask)
        l_pred = lc.leader_share * l_leader + lc.follower_share * l_next
        info.update(loss_pred_leader=float(l_leader.detach()), loss_pred=float(l_pred.detach()))
        return l_pred, info

    # ---------------------------------------------------------------- inference
    @torch.no_grad()
    def scene(self, batch: dict) -> dict[str, Any]:
        """Current Gaussians, the world model's predictions and the policy output (for renders/reports)."""
        v = self.encode(batch)
        out: dict[str, Any] = {"policy": self.act(v, batch)}
        if self.regressor is not None:
            g = self.gaussians(v, batch)
            out["gaussians"] = g
            if self.world_model is not None and "action" in batch:
                out["leader"], out["next"] = self.predict_next(g, batch)
        return out
