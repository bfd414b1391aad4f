"""Colour-swap augmentation: permute the task objects' colours and the instruction's colour words alike.

Tasks that name objects by colour (``bimanual_dual_push_buttons``: "push the green and the blue buttons",
three buttons whose colours are shuffled over three slots) need the policy to ground each colour word in
the pixels of that colour. From 50 demos a policy can instead learn where buttons usually are; measured
(docs/experiments.md, run AL) most of its failures press a wrong button. Here one permutation of the RGB
channels is applied to every *task object* pixel (not the arms, not the background) of the current and
next-keyframe images, and the same permutation to the colour words: a red cap (dominant R channel) moved to
the G channel is a green cap, and the word "red" becomes "green". The same physical buttons stay named, so
the actions do not change; each stored scene is seen with every assignment of colours to objects.

Only the three primaries, whose words map to the channels they dominate: ``COLOUR_WORDS[i]`` <-> channel
i. Colour words are re-sorted into that order, the order task templates name them in, so the instructions
stay ones evaluation gives. A sample whose instruction has no colour word is returned as it is.
Measured alone (run AN, dual_push_buttons): no gain, 26% against AH's 30%; the policies it trained still
ignore the instruction (docs/scripts/instruction_sensitivity.py).
"""

from __future__ import annotations

import re
from collections.abc import Callable

import numpy as np

from mgpp.data.labels import DEFAULT_CLASSES

COLOUR_WORDS = ("red", "green", "blue")  # word i names the colour that channel i dominates
_WORD = re.compile(r"\b(" + "|".join(COLOUR_WORDS) + r")\b")
NOT_OBJECTS = ("background", "stabilizing_arm", "acting_arm")  # role classes left as they are


def swap_words(instruction: str, perm: np.ndarray) -> str:
    """Each colour word i -> COLOUR_WORDS[perm[i]], then the words re-sorted into COLOUR_WORDS order in
    the slots they fill ("push the green and the red buttons" -> "... the red and the green ...")."""
    spans = list(_WORD.finditer(instruction))
    words = sorted(
        (COLOUR_WORDS[perm[COLOUR_WORDS.index(m.group(1))]] for m in spans), key=COLOUR_WORDS.index
    )
    out, end = [], 0
    for m, word in zip(spans, words, strict=True):
        out += [instruction[end : m.start()], word]
        end = m.end()
    return "".join(out) + instruction[end:]


def permute_object_pixels(
    rgb: np.ndarray, labels: np.ndarray, objects: np.ndarray, perm: np.ndarray
) -> np.ndarray:
    """[H, W, 3] image with the pixels whose label is in ``objects`` moved channel i -> channel perm[i]."""
    out = rgb.copy()
    mask = np.isin(labels, objects)  # [H, W]
    moved = np.empty_like(rgb[mask])
    moved[:, perm] = rgb[mask]
    out[mask] = moved
    return out


class ColourSwap:
    """`SampleDataset` transform: one channel permutation per sample (uniform over the 6, identity
    included), applied to the task objects' pixels of every camera, current and next keyframe, and to the
    instruction's colour words. Deterministic per (seed, draw) like `SampleAugmentation`."""

    def __init__(self, seed: int = 0, classes: dict[str, int] | None = None):
        classes = DEFAULT_CLASSES if classes is None else classes
        self.seed = int(seed)
        skip = {classes[c] for c in NOT_OBJECTS if c in classes}
        self.objects = np.asarray(sorted(set(classes.values()) - skip))  # labels whose pixels are recoloured
        self._calls = 0

    def permutation(self, sample: dict) -> np.ndarray:
        """The channel permutation [3] this sample gets: perm[i] is where channel i goes."""
        if "draw" in sample:
            return np.random.default_rng([self.seed, 2, int(sample["draw"])]).permutation(len(COLOUR_WORDS))
        self._calls += 1
        return np.random.default_rng([self.seed, 3, self._calls]).permutation(len(COLOUR_WORDS))

    def __call__(self, sample: dict) -> dict:
        if not _WORD.search(sample["instruction"]):
            return sample
        perm = self.permutation(sample)
        out = {**sample, "instruction": swap_words(sample["instruction"], perm)}
        for key in ("obs", "next_obs"):
            out[key] = {
                cam: {
                    **frame,
                    "rgb": permute_object_pixels(frame["rgb"], frame["labels"], self.objects, perm),
                }
                for cam, frame in sample[key].items()
            }
        return out


class Compose:
    """One `SampleDataset` transform running ``transforms`` in order (a class: workers pickle it)."""

    def __init__(self, *transforms: Callable[[dict], dict]):
        self.transforms = transforms

    def __call__(self, sample: dict) -> dict:
        for t in self.transforms:
            sample = t(sample)
        return sample
