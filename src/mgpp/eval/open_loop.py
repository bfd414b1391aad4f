"""`mgpp diagnose`: open-loop diagnostics on stored demos, as a short plain-text table.

The metrics (decoded actions against the expert's, render PSNRs of the present and the predicted next
keyframe) are computed by `mgpp.train.validation`, which the trainer's validation runs too; see there.
"""

from __future__ import annotations

from typing import Any

from mgpp.sim.types import ARMS
from mgpp.train.validation import ASSIGNMENTS, RENDER_CAMERAS, open_loop

__all__ = ["RENDER_CAMERAS", "format_open_loop", "open_loop"]


def format_open_loop(result: dict[str, Any]) -> str:
    """A short plain-text table of an `open_loop` result."""
    lines = [f"open-loop on {result['samples']} of {result['of_samples']} samples"]
    lines.append("arm     trans med cm  exact  <=1 vox  <=2 cm  rot med deg  grip acc  coll acc")
    for arm, m in {**result["arms"], "both": result["all"]}.items():
        lines.append(
            f"{arm:<7} {m['trans_err_cm_median']:>12.2f}  {m['exact_voxel']:>5.0%}  {m['within_1_voxel']:>7.0%}  "
            f"{m['within_2_cm']:>6.0%}  {m['rot_err_deg_median']:>11.1f}  {m['gripper_acc']:>8.0%}  "
            f"{m['collision_acc']:>8.0%}"
        )
    lines.append("per keyframe (both arms): " + ", ".join(
        f"k{k} {100 * (m[ARMS[0]]['within_1_voxel'] + m[ARMS[1]]['within_1_voxel']) / 2:.0f}% <=1vox "
        f"grip {100 * (m[ARMS[0]]['gripper_acc'] + m[ARMS[1]]['gripper_acc']) / 2:.0f}%"
        for k, m in result["per_keyframe"].items()
    ))  # fmt: skip
    by = result.get("by_start")
    if by:
        lines.append("both arms <=1 vox, by start frame: " + ", ".join(
            f"{k.replace('_', ' ')} {m['both_within_1_voxel']:.0%} of {m['samples']}"
            for k, m in by.items() if m["samples"]
        ))  # fmt: skip
    a = result.get("assignment")
    if a and a["samples"]:
        lines.append(
            f"assignment ({a['samples']} samples, at = within {a['threshold_cm']:g} cm): "
            + ", ".join(f"{k.replace('_', ' ')} {a[k]}" for k in ASSIGNMENTS)
        )
    for cam, m in result.get("render", {}).items():
        parts = [
            f"current {m['current_psnr']:.1f} dB (in bounds {m['current_psnr_inbounds']:.1f}, "
            f"arms/objects {m['current_psnr_fg']:.1f})"
        ]
        if "copy_psnr" in m:
            parts.append(f"copy-current {m['copy_psnr']:.1f} (changed px {m['copy_psnr_changed']:.1f})")
        for name in ("leader", "follower"):
            if f"{name}_psnr" in m:
                parts.append(f"{name} {m[f'{name}_psnr']:.1f} (changed px {m[f'{name}_psnr_changed']:.1f})")
        lines.append(f"render {cam}: " + ", ".join(parts))
    return "\n".join(lines)
