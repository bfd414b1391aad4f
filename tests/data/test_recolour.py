import pickle

import numpy as np
import pytest

from mgpp.data.augment import SampleAugmentation
from mgpp.data.collect import CollectConfig, collect
from mgpp.data.episode import read_episode
from mgpp.data.labels import DEFAULT_CLASSES
from mgpp.data.recolour import COLOUR_WORDS, ColourSwap, Compose, swap_words
from mgpp.data.samples import SampleDataset, build_samples
from mgpp.geometry.voxel import SCENE_BOUNDS


def test_swap_words_maps_each_word_and_keeps_the_templates_order():
    text = "push the red and the green buttons"
    assert swap_words(text, np.array([0, 1, 2])) == text
    assert swap_words(text, np.array([1, 0, 2])) == text  # red <-> green: the same pair, re-sorted
    assert (
        swap_words(text, np.array([2, 0, 1])) == "push the red and the blue buttons"
    )  # red->blue, green->red
    assert swap_words("push the green and the blue buttons", np.array([0, 2, 1])) == (
        "push the green and the blue buttons"
    )
    assert swap_words("lift the tray", np.array([2, 1, 0])) == "lift the tray"
    assert swap_words("a reddish box", np.array([2, 1, 0])) == "a reddish box"  # whole words only


@pytest.fixture(scope="module")
def buttons(tmp_path_factory):
    out = tmp_path_factory.mktemp("buttons")
    collect(
        CollectConfig(
            "bimanual_dual_push_buttons", 1, out, resolution=64, cameras=("front", "overhead"), progress=False
        )
    )
    return out


def test_colour_swap_recolours_the_buttons_and_renames_them_alike(buttons):
    index = build_samples(buttons)
    plain = SampleDataset(index, ["front", "overhead"], 50, SCENE_BOUNDS)
    swap = ColourSwap(seed=3)
    swapped = SampleDataset(index, ["front", "overhead"], 50, SCENE_BOUNDS, transform=swap)
    rec = read_episode(index.samples[0].file, cameras=["front"])
    button_of = {n.removesuffix("_button"): i for i, n in rec.instance_names.items() if n.endswith("_button")}
    assert set(button_of) == set(COLOUR_WORDS)
    seen = set()
    for draw in range(12):
        a, b = plain[(0, draw)], swapped[(0, draw)]
        perm = swap.permutation({"draw": draw})
        seen.add(tuple(perm))
        named = [w for w in COLOUR_WORDS if w in a["instruction"].split()]
        # the same physical buttons are named, each by the colour it now shows
        assert {COLOUR_WORDS[perm[COLOUR_WORDS.index(w)]] for w in named} == {
            w for w in COLOUR_WORDS if w in b["instruction"].split()
        }
        for key in ("obs", "next_obs"):
            seg = rec.frames["front"]["seg"][
                [index.samples[0].start_pos, index.samples[0].next_pos][key == "next_obs"]
            ]
            before, after = a[key]["front"]["rgb"], b[key]["front"]["rgb"]
            for colour, inst in button_of.items():
                pixels = after[seg == inst].astype(float)
                assert len(pixels) > 3
                assert pixels.mean(0).argmax() == perm[COLOUR_WORDS.index(colour)]
            objects = np.isin(a[key]["front"]["labels"], [DEFAULT_CLASSES["task_objects"]])
            assert np.array_equal(before[~objects], after[~objects])  # arms and background untouched
        assert all(np.array_equal(a["target"][k], b["target"][k]) for k in a["target"])  # the actions stay
    assert len(seen) > 1


def test_colour_swap_passes_samples_without_colour_words(buttons):
    swap = ColourSwap(seed=0)
    sample = {"instruction": "lift the tray", "draw": 1, "obs": {}, "next_obs": {}}
    assert swap(sample) is sample


def test_the_composed_transform_pickles_for_dataloader_workers():
    t = Compose(SampleAugmentation(SCENE_BOUNDS, seed=1), ColourSwap(seed=1))
    again = pickle.loads(pickle.dumps(t))
    assert [type(x) for x in again.transforms] == [SampleAugmentation, ColourSwap]
