import logging
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from mgpp.allocator import keep_freed_memory
from mgpp.sim.gl import select_gl_backend

select_gl_backend()  # EGL, else OSMesa, before any test module imports mujoco
# A test's Ray cluster (`ray_cluster`) on 127.0.0.1 only: Ray gives a Linux node the address of its network
# interface unless this is off (read as ray is imported; inherited by the commands the tests start)
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
keep_freed_memory()  # as every mgpp command does (tests/test_allocator.py checks both settings apart)

# bench/_scenes.py (test scenes of Gaussians) is shared with the bench scripts; appended, so it shadows nothing.
sys.path.append(str(Path(__file__).resolve().parents[1] / "bench"))

import pytest  # noqa: E402

# A suite started in the background by a shell without job control (`nohup make test &`) inherits SIGINT
# ignored, and so would every command the tests start (Python installs no Ctrl-C handler then): the tests
# that press Ctrl-C need a terminal's default. A handler set here is reset to the default in each child.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def _tiny_config(method: str = "mgpp", seed: int = 0):
    """The smallest agent that exercises every branch: 20^3 voxels, 64 patch tokens, 512 Gaussians."""
    from mgpp.models.configuration_mgpp import make_config
    from mgpp.models.encoder import EncoderConfig
    from mgpp.models.gaussians import GaussianConfig
    from mgpp.models.policy import PolicyConfig
    from mgpp.models.world_model import DeformationConfig

    cfg = make_config(method, "cpu", seed=seed)
    cfg.inputs.voxel_size = 20
    cfg.encoder = EncoderConfig(stage_channels=(4, 8, 16, 16), out_channels=16)
    cfg.policy = PolicyConfig(
        num_latents=32, latent_dim=64, arm_self_attn_layers=1, joint_self_attn_layers=1, latent_heads=2,
        latent_dim_head=16, cross_dim_head=16, im_channels=16, final_dim=16, final_kernel=1, mlp_dim=64,
    )  # fmt: skip
    cfg.gaussians = GaussianConfig(hidden=64, blocks=2, num_points=512, init_opacity=0.2, init_scale=0.02)
    cfg.deformation = DeformationConfig(leader_hidden=32, follower_hidden=64, single_hidden=64, blocks=2)
    cfg.loss.pred_warmup_steps, cfg.loss.task_warmup_steps = 2, 4
    return cfg


@pytest.fixture(scope="session")
def tiny_config():
    """Factory: tiny_config(method="mgpp", seed=0) -> AgentConfig."""
    return _tiny_config


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Two real demos of bimanual_lift_tray, all six cameras at 32x32 (one dataset folder)."""
    from mgpp.data.collect import CollectConfig, collect
    from mgpp.sim.types import CAMERAS

    out = tmp_path_factory.mktemp("tiny") / "bimanual_lift_tray"
    collect(
        CollectConfig("bimanual_lift_tray", 2, out, resolution=32, cameras=tuple(CAMERAS), progress=False)
    )
    return out


@pytest.fixture(scope="session")
def ray_cluster():
    """A local Ray cluster of 2 CPUs on loopback, started by this pytest process (a start costs seconds: one
    per process, shared by the --ray tests); yields its address for ``--ray``. mgpp uses the connection the
    process already has (`mgpp.cluster.ray_session`); a command started by a test connects by the address."""
    import ray

    ray.init(  # "local": a new cluster of this process even where `ray start` left one on the machine
        address="local",
        num_cpus=2,
        include_dashboard=False,
        object_store_memory=128 * 2**20,
        logging_level=logging.WARNING,
    )
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def _descendants(pid: int) -> list[int]:
    found, todo = [], [pid]
    while todo:
        for task in Path(f"/proc/{todo.pop()}/task").glob("*"):
            try:
                children = [int(c) for c in (task / "children").read_text().split()]
            except OSError:  # exited while listed
                continue
            found += children
            todo += children
    return found


def _spawned_children(pid: int) -> list[int]:
    """The multiprocessing spawn children of ``pid`` (not its resource tracker). A child that exits while
    it is listed (a short-lived helper process) is skipped, as is a parent that just exited."""
    found = []
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except FileNotFoundError:
        return found
    for child in children:
        try:
            cmd = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ")
        except (FileNotFoundError, ProcessLookupError):
            continue
        if b"spawn_main" in cmd:
            found.append(int(child))
    return found


@pytest.fixture(scope="session")
def pool_workers():
    """Factory: pool_workers(pid) -> pids of the worker processes a `--workers N` pool of process ``pid``
    runs now (collect's, eval's)."""
    return _spawned_children


@pytest.fixture(scope="session")
def kill_pool_worker():
    """Factory: kill_pool_worker(proc, into_s, ready=None) SIGKILLs one of the two pool workers of the
    running `--workers 2` command ``proc``, ``into_s`` seconds after both appeared (and ``ready()`` holds),
    and returns its pid; None if the command ended first or nothing appeared within 300 s."""

    def kill(proc: subprocess.Popen, into_s: float, ready=None) -> int | None:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            workers = _spawned_children(proc.pid)
            if len(workers) == 2 and (ready is None or ready()):
                time.sleep(into_s)
                os.kill(workers[0], signal.SIGKILL)
                return workers[0]
            time.sleep(0.2)
        return None

    return kill


@pytest.fixture(scope="session")
def ray_workers():
    """Factory: ray_workers(b"ray::NAME", simulating=False) -> pids of the workers of this process's
    `ray_cluster` running a task of that name now (a Ray worker's process title is ``ray::<task name>``,
    ``ray::IDLE`` between tasks); with ``simulating``, only those whose simulator has rendered (its GL library
    is loaded: mgpp's modules load none, an env's first frame does). Only processes under this pytest
    process are looked at: it started the cluster."""

    def find(title: bytes, simulating: bool = False) -> list[int]:
        pids = []
        for pid in _descendants(os.getpid()):
            try:
                if not Path(f"/proc/{pid}/cmdline").read_bytes().startswith(title):
                    continue
                if simulating and not re.search(
                    rb"lib(EGL|OSMesa|GL)\.so", Path(f"/proc/{pid}/maps").read_bytes()
                ):
                    continue
            except OSError:  # exited while looked at
                continue
            pids.append(pid)
        return pids

    return find


class FullDisk:
    """Runs a command whose output folder lies on a disk that fills up: a tmpfs of the given size mounted on
    that folder in the command's own mount namespace (``unshare -m`` as root, ``unshare -rm`` where user
    namespaces are allowed; nothing is mounted outside it, and the mount goes with the command), or, where
    neither works, every file of the command capped at that size by RLIMIT_FSIZE (then a write is refused
    with EFBIG, "File too large", instead of ENOSPC). ``how`` says which; ``refusal`` is the message."""

    def __init__(self) -> None:
        import shutil
        import subprocess
        import tempfile

        self.unshare: list[str] | None = None
        if shutil.which("unshare"):
            with tempfile.TemporaryDirectory() as d:
                for prefix in (["unshare", "-m"], ["unshare", "-rm"]):
                    probe = [*prefix, "sh", "-c", 'mount -t tmpfs -o size=64k tmpfs "$0"', d]
                    if subprocess.run(probe, capture_output=True, timeout=60).returncode == 0:
                        self.unshare = prefix
                        break
        self.how = "tmpfs" if self.unshare else "RLIMIT_FSIZE"
        self.refusal = "No space left on device" if self.unshare else "File too large"

    def run(
        self, cmd: list[str], folder: Path, size: int, timeout: float = 300
    ) -> tuple[int, str, list[str]]:
        """(exit status, stderr, the files and folders left under ``folder``) of ``cmd`` run with ``folder``
        (made here, empty) on a disk of ``size`` bytes."""
        import os
        import subprocess

        folder.mkdir(parents=True)
        if self.unshare:  # the listing is taken inside the namespace, where the tmpfs is
            script = (
                'mount -t tmpfs -o size="$1" tmpfs "$0" || exit 97; shift; "$@"; rc=$?; '
                'echo "@@left@@"; find "$0" -mindepth 1 -printf "%P\\n"; exit $rc'
            )
            res = subprocess.run([*self.unshare, "sh", "-c", script, str(folder), str(size), *cmd],
                                 capture_output=True, text=True, timeout=timeout)  # fmt: skip
            assert res.returncode != 97, res.stderr
            left = res.stdout.split("@@left@@\n", 1)[1].splitlines()
            return res.returncode, res.stderr, sorted(left)

        def cap() -> None:  # in the child, before exec; Python ignores SIGXFSZ, so a write gets EFBIG
            import resource

            resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))

        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, preexec_fn=cap)
        left = [str(Path(r, n).relative_to(folder)) for r, ds, fs in os.walk(folder) for n in ds + fs]
        return res.returncode, res.stderr, sorted(left)

    def run_read_only(self, cmd: list[str], folder: Path, timeout: float = 300) -> tuple[int, str, str]:
        """(exit status, stderr, the system's word for the refusal) of ``cmd`` with ``folder`` (made here)
        on a read-only filesystem (a tmpfs mounted ``ro``, as above), or where none can be mounted and this
        is not root, a folder without write permission; skipped where neither can be had."""
        import os
        import subprocess

        folder.mkdir(parents=True)
        if self.unshare:
            script = 'mount -t tmpfs -o ro,size=64k tmpfs "$0" || exit 97; exec "$@"'
            res = subprocess.run([*self.unshare, "sh", "-c", script, str(folder), *cmd],
                                 capture_output=True, text=True, timeout=timeout)  # fmt: skip
            assert res.returncode != 97, res.stderr
            return res.returncode, res.stderr, "Read-only file system"
        if os.geteuid() == 0:  # root writes through permissions
            pytest.skip("no read-only mount here (unshare refused) and root ignores permissions")
        folder.chmod(0o555)
        try:
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        finally:
            folder.chmod(0o755)
        return res.returncode, res.stderr, "Permission denied"


@pytest.fixture(scope="session")
def full_disk() -> FullDisk:
    return FullDisk()
