"""The command line's fork servers: a comparison's workers start with its modules imported."""

import subprocess
import sys

COMPARE_SERVER = """
import sys
from velheal.healing.executor import process_pool, start_fork_server
from velheal.pipelines.cli import COMPARISON_PRELOAD


def probe():
    return "velheal.pipelines.compare" in sys.modules, "velheal.estimator.fused" in sys.modules


if __name__ == "__main__":
    assert "velheal.pipelines.compare" not in sys.modules
    start_fork_server(COMPARISON_PRELOAD)
    with process_pool(1) as pool:
        print(*pool.submit(probe).result(), sep="|")
"""


def test_a_comparisons_workers_are_forked_with_its_modules_imported(tmp_path):
    script = tmp_path / "server.py"
    script.write_text(COMPARE_SERVER)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "True|True"
