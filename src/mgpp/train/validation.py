"""Open-loop metrics on stored demos: how far the policy's decoded actions are from the expert's, and
how well the Gaussian branch renders the present and predicts the next keyframe.

Cheap (seconds to minutes, no simulation), so it steers training before closed-loop rollouts do: the
trainer's validation (`val_every`) computes them here, and `mgpp diagnose` (`mgpp.eval.open_loop`)
prints them. Every sample of the given folders (or an evenly spaced subset) is read without
augmentation, decoded by the same `mgpp.models.decoding.Decoder` evaluation uses, as a first step
(its no-op repair only acts on a no-op repeated over two closed-loop steps), and compared
with the expert's continuous next-keyframe action. Render quality is PSNR per camera of:
- current: the current Gaussians against the current image;
- leader / follower: the world model's next-keyframe prediction (under the expert's next actions, as in
  training) against the true next image;
- copy: the current image against the next one, the score of a world model that predicts no motion;
each on the whole image and on the "moving" pixels (arms or objects in the current or next label map).
Translation is also scored by where a sample starts (``by_start``): the episode's first frame (the first
decision, made from the home pose), the frames the keyframe executor observes from (that one and each
action keyframe: what closed loop asks), and PerAct2's every-10th frames in between, from which the arms'
half-done path can give the target away (a policy can score well there and at chance on the first frame).
The current render is also scored on the pixels whose depth lies inside the scene bounds
(``current_psnr_inbounds``): Gaussians are anchored there only, so the floor and walls beyond the
bounds render as the background colour, and on the whole image even a perfect in-bounds render scores
about 8 dB on front and 10 dB on overhead (measured on the lift_tray demos).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from mgpp.errors import UserError
from mgpp.sim.types import ARMS

RENDER_CAMERAS = ("front", "overhead")  # the cameras the render metrics use by default
# Assignment: a decoded position within this distance (cm) of an expert target is "at" that target. Only
# samples whose two expert targets lie more than twice this apart are counted, so "at" is never ambiguous.
ASSIGN_CM = 3.0
ASSIGNMENTS = ("both_right", "shared", "swapped", "one_right", "one_other", "neither")


def assignment(pred: np.ndarray, true: np.ndarray) -> str | None:
    """How two arms' decoded positions ``pred`` [2, 3] (m) sit on the expert's targets ``true`` [2, 3]: each
    on its own, both on one, each on the other's, one on its own or one on the other's (the other arm on
    neither target), or neither on any;
    None where the targets are too close to tell (see ASSIGN_CM). A bimanual error that per-arm medians
    hide: run M's left arm took the right arm's button on 25% of held-out samples."""
    if 100.0 * np.linalg.norm(true[0] - true[1]) <= 2 * ASSIGN_CM:
        return None
    at = 100.0 * np.linalg.norm(pred[:, None] - true[None], axis=-1) <= ASSIGN_CM  # [pred arm, target arm]
    if at[0, 0] and at[1, 1]:
        return "both_right"
    if at[:, 0].all() or at[:, 1].all():
        return "shared"
    if at[0, 1] and at[1, 0]:
        return "swapped"
    if at[0, 0] or at[1, 1]:
        return "one_right"
    return "one_other" if at[0, 1] or at[1, 0] else "neither"


def _psnr(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """PSNR in dB of images [H, W, 3] in [0, 1] (optionally over mask [H, W] pixels only)."""
    err = (pred - target).square().mean(-1)
    if mask is not None:
        if not bool(mask.any()):
            return float("nan")
        err = err[mask]
    mse = float(err.mean())
    return 10.0 * math.log10(1.0 / max(mse, 1e-10))


def _inbounds(frame: dict, b: int, bounds: Any) -> torch.Tensor:  # [H, W] bool
    """Pixels of row b whose depth back-projects inside the scene bounds (what Gaussians can cover)."""
    from mgpp.geometry.pointcloud import pixels_in_bounds

    rows = slice(b, b + 1)
    return pixels_in_bounds(
        frame["depth"][rows], frame["intrinsics"][rows], frame["extrinsics"][rows], bounds
    )[0]


def _angle_deg(q_pred: np.ndarray, q_true: np.ndarray) -> np.ndarray:  # [N, 4] xyzw -> [N]
    rel = Rotation.from_quat(q_pred).inv() * Rotation.from_quat(q_true)
    return np.degrees(rel.magnitude())


def _summary(rows: list[dict]) -> dict[str, float]:
    err = np.array([r["trans_err_cm"] for r in rows])
    rot = np.array([r["rot_err_deg"] for r in rows])
    return {
        "n": len(rows),
        "trans_err_cm_median": float(np.median(err)),
        "trans_err_cm_mean": float(err.mean()),
        "exact_voxel": float(np.mean([r["exact"] for r in rows])),
        "within_1_voxel": float(np.mean([r["within1"] for r in rows])),
        "within_2_cm": float((err <= 2.0).mean()),
        "rot_err_deg_median": float(np.median(rot)),
        "rot_within_10_deg": float((rot <= 10.0).mean()),
        "gripper_acc": float(np.mean([r["gripper_ok"] for r in rows])),
        "collision_acc": float(np.mean([r["collision_ok"] for r in rows])),
    }


@torch.no_grad()
def open_loop(
    agent: Any,
    language: Any,
    data: Sequence[str | Path],
    max_samples: int | None = None,  # evenly spaced subset of the samples; None = all
    batch_size: int = 4,
    render_cameras: Sequence[str] = RENDER_CAMERAS,  # () = no render metrics
    progress: bool = False,
    decoding: Any = None,  # a DecodingConfig; None = its defaults
) -> dict[str, Any]:
    """Open-loop metrics of ``agent`` on the samples of dataset folders ``data`` (see the module doc)."""
    from mgpp.data.samples import SampleDataset, build_samples, collate
    from mgpp.geometry.voxel import world_to_voxel
    from mgpp.models.decoding import Decoder
    from mgpp.models.inputs import build_inputs

    cfg = agent.cfg
    decoder = Decoder(decoding)
    cams = cfg.cameras_needed
    render_cameras = [c for c in render_cameras if c in cams] if agent.regressor is not None else []
    index = build_samples([str(d) for d in data], cams)
    n = len(index)
    if not n:
        raise UserError(f"open-loop: no samples in {[str(d) for d in data]}")
    # where the executor observes (`executor_start_steps`): each episode's first frame and every action
    # keyframe but the last, i.e. every sample's target, so the index gives them without a second read
    executor = {(s.file, 0) for s in index.samples} | {(s.file, s.next_step) for s in index.samples}
    picks = list(range(n))
    if max_samples is not None and max_samples < n:
        picks = sorted({int(i) for i in np.linspace(0, n - 1, max_samples).round()})
    ds = SampleDataset(index, cams, cfg.inputs.voxel_size, cfg.inputs.bounds, classes=cfg.classes)
    device = next(agent.parameters()).device
    was_training = agent.training
    agent.eval()
    rows: list[dict] = []
    kinds: list[str | None] = []  # per sample, see `assignment`
    # per sample: starts at frame 0, starts where the executor observes, both arms within one voxel
    starts: list[tuple[bool, bool, bool]] = []
    renders: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    chunks = [picks[i : i + batch_size] for i in range(0, len(picks), batch_size)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(picks), desc="open-loop", unit="sample", dynamic_ncols=True)
    try:
        for chunk in chunks:
            batch = collate([ds[i] for i in chunk])
            inputs = build_inputs(batch, cfg.inputs, language, device)
            v = agent.encode(inputs)
            out = agent.act(v, inputs)
            decoded = decoder.decode(agent, v, inputs, out, remember=False)
            pred_pos = np.stack([[d.arms[a].pos for a in ARMS] for d in decoded])  # [B, 2, 3]
            pred_idx = world_to_voxel(pred_pos, cfg.inputs.bounds, cfg.inputs.voxel_size)
            act, tgt = batch["action"], batch["target"]
            for j, i in enumerate(chunk):
                kinds.append(assignment(pred_pos[j], act["pos"][j].numpy()))
                s = index.samples[i]
                both = bool(np.abs(pred_idx[j] - tgt["trans_index"][j].numpy()).max() <= 1)
                starts.append((s.start_step == 0, (s.file, s.start_step) in executor, both))
                ordinal = s.actions_taken  # index of the target among the episode's action keyframes
                for a, arm in enumerate(ARMS):
                    d = decoded[j].arms[arm]
                    true_idx = tgt["trans_index"][j, a].numpy()
                    rows.append(
                        {
                            "arm": arm,
                            "keyframe": ordinal,
                            "trans_err_cm": 100.0 * float(np.linalg.norm(d.pos - act["pos"][j, a].numpy())),
                            "exact": bool((pred_idx[j, a] == true_idx).all()),
                            "within1": bool(np.abs(pred_idx[j, a] - true_idx).max() <= 1),
                            "rot_err_deg": float(
                                _angle_deg(d.quat[None], act["quat"][j, a].numpy()[None].astype(np.float64))[
                                    0
                                ]
                            ),
                            "gripper_ok": int(d.gripper_open) == int(tgt["gripper_open"][j, a]),
                            "collision_ok": int(d.ignore_collisions) == int(tgt["ignore_collisions"][j, a]),
                        }
                    )
            if render_cameras:
                _render_metrics(agent, v, inputs, render_cameras, renders)
            if bar is not None:
                bar.update(len(chunk))
    finally:
        if bar is not None:
            bar.close()
        agent.train(was_training)
    result: dict[str, Any] = {
        "samples": len(picks),
        "of_samples": n,
        "arms": {arm: _summary([r for r in rows if r["arm"] == arm]) for arm in ARMS},
        "per_keyframe": {
            str(k): {
                arm: _summary([r for r in rows if r["arm"] == arm and r["keyframe"] == k]) for arm in ARMS
            }
            for k in sorted({r["keyframe"] for r in rows})
        },
    }
    result["all"] = _summary(rows)
    counted = [k for k in kinds if k is not None]
    result["assignment"] = {
        "threshold_cm": ASSIGN_CM,
        "samples": len(counted),
        **{k: counted.count(k) for k in ASSIGNMENTS},
    }
    groups = {
        "first_frame": [b for first, _, b in starts if first],
        "executor_starts": [b for _, ex, b in starts if ex],
        "in_between": [b for _, ex, b in starts if not ex],
    }
    result["by_start"] = {  # both arms within one voxel of their targets, by where the sample starts
        k: {"samples": len(v), "both_within_1_voxel": float(np.mean(v)) if v else float("nan")}
        for k, v in groups.items()
    }
    if render_cameras:
        result["render"] = {
            cam: {k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan") for k, v in m.items()}
            for cam, m in renders.items()
        }
    return result


def _render_metrics(
    agent: Any, v: torch.Tensor, inputs: dict, cameras: Sequence[str], acc: dict[str, dict[str, list[float]]]
) -> None:
    """Append per-image PSNRs of one batch to ``acc[camera][metric]``."""
    from mgpp.models.inputs import batch_row

    g = agent.gaussians(v, inputs)  # anchors from the stream for draws outside training steps
    leader, nxt = (None, None)
    if agent.world_model is not None:
        leader, nxt = agent.predict_next(g, inputs)
    background = agent.cfg.classes.get("background", 0)
    bounds = agent.cfg.inputs.bounds
    for b in range(v.shape[0]):
        gb = g.select(b)
        for cam in cameras:
            cur = agent.camera_view(batch_row(inputs["obs"][cam], b), cam)
            r = agent.render_views(gb, cur)["rgb"][0, 0]
            truth = cur["rgb"][0, 0]
            acc[cam]["current_psnr"].append(_psnr(r, truth))
            fg_cur = cur["labels"][0, 0] != background
            acc[cam]["current_psnr_fg"].append(_psnr(r, truth, fg_cur))
            acc[cam]["current_psnr_inbounds"].append(
                _psnr(r, truth, _inbounds(inputs["obs"][cam], b, bounds))
            )
            if nxt is None:
                continue
            t = agent.camera_view(batch_row(inputs["next_obs"][cam], b), cam)
            nxt_truth = t["rgb"][0, 0]
            moving = fg_cur | (t["labels"][0, 0] != background)
            changed = moving & ((truth - nxt_truth).abs().amax(-1) > 0.05)
            acc[cam]["copy_psnr"].append(_psnr(truth, nxt_truth))
            acc[cam]["copy_psnr_changed"].append(_psnr(truth, nxt_truth, changed))
            for name, pred in (("follower", nxt), ("leader", leader)):
                if pred is None:
                    continue
                rp = agent.render_views(pred.select(b), t)["rgb"][0, 0]
                acc[cam][f"{name}_psnr"].append(_psnr(rp, nxt_truth))
                acc[cam][f"{name}_psnr_changed"].append(_psnr(rp, nxt_truth, changed))
