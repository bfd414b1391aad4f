"""Property: any truncation or byte flip of a real episode file or a manifest ends in a clear one-line error
from `validate` and from the sample index, or reads back exactly what was written. Never a hang, a crash
(another exception type) or silently changed data."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mgpp.data.dataset import load_manifest, validate_dataset
from mgpp.data.episode import EpisodeError, read_episode, validate_episode
from mgpp.data.samples import SampleDataset, build_samples
from mgpp.errors import UserError

SETTINGS = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


@pytest.fixture(scope="module")
def real_dataset(tmp_path_factory) -> Path:
    """One real demo (bimanual_push_box, two cameras at 16 px), written by `collect`."""
    from mgpp.data.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("real") / "ds"
    collect(
        CollectConfig(
            "bimanual_push_box", 1, out, resolution=16, cameras=("front", "wrist_left"), progress=False
        )
    )
    return out


def _samples(d: Path) -> list[dict]:
    index = build_samples(d, ["front", "wrist_left"])
    ds = SampleDataset(index, ["front", "wrist_left"])
    return [ds[i] for i in range(len(index))]


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
    return a == b


def _one_line(e: BaseException, path: Path | None = None) -> None:
    """One line, naming ``path`` (as given or resolved) if given."""
    msg = str(e)
    assert msg and "\n" not in msg, msg
    if path is not None:
        assert str(path) in msg or str(path.resolve()) in msg, msg


def _user_error(e: BaseException, path: Path) -> None:
    """The user's one-line error (exit 2 from the CLI, not an internal error) naming ``path``: a file, or
    for a folder any file in it (the manifest, or the episode an entry names)."""
    assert isinstance(e, UserError), f"{type(e).__name__}: {e}"
    _one_line(e, path)


def _damaged(src: Path, dst: Path, cut: int | None, flips: list[tuple[float, int]]) -> None:
    data = bytearray(src.read_bytes())
    for where, xor in flips:
        data[int(where * (len(data) - 1))] ^= xor
    dst.write_bytes(bytes(data if cut is None else data[: cut % len(data)]))


# where in the file a flip lands; no subnormals: a library loaded earlier in the same test process may
# set flush-to-zero (seen under pytest-xdist), and hypothesis then refuses to draw them
fraction = st.floats(0, 1, allow_subnormal=False)
damage = st.one_of(
    st.tuples(st.integers(0, 10**9), st.just([])),  # truncation
    st.tuples(st.none(), st.lists(st.tuples(fraction, st.integers(1, 255)), min_size=1, max_size=4)),
)


@SETTINGS
@given(damage)
def test_damaged_episode_is_an_error_or_unchanged(real_dataset, tmp_path_factory, case):
    cut, flips = case
    d = tmp_path_factory.mktemp("ep")
    shutil.copytree(real_dataset, d / "ds")
    path = d / "ds" / "episodes" / "episode_000000.h5"
    _damaged(real_dataset / "episodes" / path.name, path, cut, flips)
    try:
        validate_episode(path)
    except EpisodeError as e:
        _one_line(e, path)
        assert any(str(path) in p for p in validate_dataset(d / "ds"))
        try:  # the training index refuses it as well, at the latest when a broken sample is read ...
            samples = _samples(d / "ds")
        except Exception as e:  # noqa: BLE001 - whatever it is, it must be the user's error naming the file
            _user_error(e, path)
            return
        # ... or no sample reads the damaged bytes (a frame between keyframes): every sample as it was
        assert all(_same(a, b) for a, b in zip(samples, _samples(real_dataset), strict=True))
        return
    # accepted: then nothing may have changed
    assert _same(vars(read_episode(path)), vars(read_episode(real_dataset / "episodes" / path.name)))


@SETTINGS
@given(damage)
def test_damaged_manifest_is_an_error_or_reported(real_dataset, tmp_path_factory, case):
    cut, flips = case
    d = tmp_path_factory.mktemp("mf") / "ds"
    shutil.copytree(real_dataset, d)
    _damaged(real_dataset / "manifest.json", d / "manifest.json", cut, flips)
    try:
        manifest = load_manifest(d)
    except Exception as e:  # noqa: BLE001 - whatever it is, it must be the user's error naming the manifest
        _user_error(e, d / "manifest.json")
        assert validate_dataset(d)
        return
    original = json.loads((real_dataset / "manifest.json").read_text())
    used = ("task", "cameras", "resolution", "episodes")  # what readers act on
    if all(_same(manifest[k], original[k]) for k in used):
        return  # a flip in an informational field (attempts, instruction_variations)
    problems = validate_dataset(d)
    assert problems, "changed manifest accepted by validate"
    for p in problems:
        _one_line(Exception(p))
    with pytest.raises(Exception) as info:
        build_samples(d, ["front", "wrist_left"])
    _user_error(info.value, d)  # the manifest, or the episode its changed entry names
