"""The MuJoCo shared library is found by pattern on every platform's naming, and its absence is a clear error."""

from pathlib import Path

import pytest

from velheal.sim.mujoco_library import mujoco_library


@pytest.mark.parametrize("files, want", [
    (["libmujoco.so.4.0.1", "_functions.cpython-311-x86_64-linux-gnu.so", "__init__.py"], "libmujoco.so.4.0.1"),
    (["libmujoco.4.0.1.dylib", "libmujoco.dylib", "_structs.cpython-312-darwin.so"], "libmujoco.dylib"),
    (["mujoco.dll", "_enums.cp313-win_amd64.pyd"], "mujoco.dll"),
])
def test_the_library_is_found_by_its_platform_name(tmp_path, files, want):
    for name in files:
        (tmp_path / name).write_bytes(b"")
    assert Path(mujoco_library(tmp_path)).name == want


def test_no_library_names_the_folder(tmp_path):
    (tmp_path / "_functions.cpython-311-x86_64-linux-gnu.so").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        mujoco_library(tmp_path)


def test_the_installed_library_is_found():
    import mujoco

    path = Path(mujoco_library())
    assert path.is_file() and path.parent == Path(mujoco.__file__).parent
