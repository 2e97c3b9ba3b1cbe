"""The compiled kernels' warm-up survives a busy start (issue 29 case 2): a flood holding every fd while numba
opens its files once cost the process its compiled kernels for life (p50 63.7 vs 27.0 ms)."""

import json
import subprocess
import sys

# a fresh process: every fd it may open is held (as a connection flood at start-up holds them) while the
# warm-up starts; the fds are let go 1.5 s later, as the flood ends
_BUSY_START = """
import json, os, resource, time
from service.vision import kernels
resource.setrlimit(resource.RLIMIT_NOFILE, (256, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))
held = []
try:
    while True:
        held.append(os.open(os.devnull, os.O_RDONLY))
except OSError:
    pass
kernels.start_warm_up()
time.sleep(1.5)
print(json.dumps(kernels.status()), flush=True)
for fd in held:
    os.close(fd)
kernels.wait_for_compiled(600)
print(json.dumps(kernels.status()))
"""


def test_a_warm_up_started_with_no_fd_left_is_retried_and_serves_compiled_once_the_fds_return():
    out = subprocess.run([sys.executable, "-c", _BUSY_START], capture_output=True, text=True, timeout=600, check=False)
    assert out.returncode == 0, out.stderr
    busy, after = (json.loads(line) for line in out.stdout.splitlines())
    assert busy["form"] == "numpy" and busy["state"] == "compiling" and "Too many open files" in busy["error"], busy
    assert after == {"form": "compiled", "state": "ready", "error": None}
    assert "retrying in" in out.stderr
