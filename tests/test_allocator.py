"""`mgpp.allocator`: freed volumes of a pass stay in the heap, so the next pass does not page-fault them in."""

import os
import subprocess
import sys

import pytest

# the policy's full-resolution head at the cpu preset's size (mgpp.models.policy: the decoder's tokens
# as a volume, the transposed conv up to 50^3, the 1x1 convs, relu, the grouped translation head, the
# pools) over [2, 32, 50^3] volumes (32 MB each); prints the minor page faults of passes 6-14, after
# five passes that let the heap settle
PROBE = """
import resource, torch
from mgpp.allocator import keep_freed_memory
threshold = keep_freed_memory()
torch.set_num_threads(1)
torch.manual_seed(0)
up = torch.nn.ConvTranspose3d(64, 32, 5, stride=5)
final_up = torch.nn.Conv3d(32, 32, 1, bias=False)
final_feat = torch.nn.Conv3d(32, 32, 1)
head = torch.nn.Conv3d(64, 2, 1, groups=2)
features = torch.randn(1, 32, 50, 50, 50)
tokens = torch.randn(1, 2, 1000, 64)
def one_pass():
    with torch.no_grad():
        vol = tokens.transpose(2, 3).reshape(2, 64, 10, 10, 10)
        u = torch.relu(up(vol))
        pre = final_up(u).view(1, 2, 32, 50, 50, 50) + final_feat(features)[:, None]
        hid = torch.relu(pre)
        return head(hid.reshape(1, 64, 50, 50, 50)), hid.flatten(3).max(-1).values
for _ in range(5):
    one_pass()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(9):
    one_pass()
print(threshold, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""
VOLUME_PAGES = 2 * 32 * 50**3 * 4 // 4096  # one volume, one fault per 4 KiB page


def _probe(default_malloc: bool) -> tuple[int, int]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}  # glibc's own tunables off
    env["MGPP_DEFAULT_MALLOC"] = "1" if default_malloc else "0"
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, check=True)
    threshold, faults = out.stdout.split()
    return int(threshold), int(faults)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_kept_memory_stops_the_page_faults_of_repeated_passes():
    kept_threshold, kept_faults = _probe(default_malloc=False)
    default_threshold, default_faults = _probe(default_malloc=True)
    assert kept_threshold >= 32 << 20 and default_threshold == 0
    # measured on the 2-core host over the 9 passes: 1-3 pages kept, 39,000 (five volumes) by default
    assert default_faults > VOLUME_PAGES, f"glibc's defaults faulted only {default_faults} pages"
    assert kept_faults < VOLUME_PAGES // 10, f"kept memory still faulted {kept_faults} pages"


def test_applied_once_per_process():
    from mgpp.allocator import keep_freed_memory

    assert keep_freed_memory() == keep_freed_memory()
