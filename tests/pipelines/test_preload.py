"""The command line's fork servers: a comparison's workers start with its modules imported, a regen's with the
simulator."""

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


def _run(tmp_path, script_text: str, *args: str) -> str:
    """The last line a script prints, run as its own process (its fork server's workers re-import it)."""
    script = tmp_path / "script.py"
    script.write_text(script_text)
    done = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, timeout=120,
                          check=False)
    assert done.returncode == 0, done.stderr
    return done.stdout.splitlines()[-1]


def test_a_comparisons_workers_are_forked_with_its_modules_imported(tmp_path):
    assert _run(tmp_path, COMPARE_SERVER) == "True|True"


REGEN_PARENT = """
import sys
from velheal.pipelines.cli import main

if __name__ == "__main__":
    code = main(["regen", sys.argv[1], "--mu", "0.5", "--out", sys.argv[2], "--quiet"])
    print(code, *(m in sys.modules for m in ("numba", "mujoco", "velheal.sim.simulator")), sep="|")
"""

REGEN_SERVER = """
import sys
from velheal.healing.executor import process_pool, start_fork_server
from velheal.pipelines.cli import REGEN_PRELOAD


def probe():
    return "velheal.sim.simulator" in sys.modules, "numba" in sys.modules, "pandas" in sys.modules


if __name__ == "__main__":
    start_fork_server(REGEN_PRELOAD)
    with process_pool(1) as pool:
        print(*pool.submit(probe).result(), sep="|")
"""


def test_a_regens_worker_has_the_simulator_and_no_pandas(tmp_path):
    """Its fork server imports the simulator while the command imports pandas to read the log: neither waits
    for the other's imports."""
    assert _run(tmp_path, REGEN_SERVER) == "True|True|False"


def test_regen_simulates_in_a_worker_and_never_imports_the_simulator_itself(tmp_path):
    from velheal.models.logio import data_root

    log = data_root() / "logs" / "lat2_step_steer_70kph.parquet"
    assert _run(tmp_path, REGEN_PARENT, str(log), str(tmp_path / "out")) == "0|False|False|False"
    assert (tmp_path / "out" / "lat2_step_steer_70kph_mu0.5.parquet").is_file()


SWEEP_SERVER = """
import sys
from velheal.healing.executor import SIMULATOR_PRELOAD, process_pool, start_fork_server


def probe():
    return ("velheal.healing.sweep" in sys.modules, "velheal.sim.simulator" in sys.modules,
            "pyarrow.parquet" in sys.modules, "pandas" in sys.modules)


if __name__ == "__main__":
    start_fork_server(SIMULATOR_PRELOAD)
    with process_pool(1) as pool:
        print(*pool.submit(probe).result(), sep="|")
"""


def test_a_sweeps_workers_have_its_modules_and_no_pandas(tmp_path):
    """They write their runs from the simulator's columns with pyarrow: the server never imports pandas (0.25 s
    on the way to the first runs)."""
    assert _run(tmp_path, SWEEP_SERVER) == "True|True|True|False"
