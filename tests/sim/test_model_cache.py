"""The composed model's text kept on disk: a new process compiles the same model without composing it again."""

import mujoco
import numpy as np
import pytest

from velheal.models.logio import load_vehicle
from velheal.sim import model as Mo


def _binary(model) -> bytes:
    buf = np.zeros(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buf)
    return buf.tobytes()


@pytest.fixture
def cache(tmp_path, monkeypatch):
    from velheal.models import diskcache

    monkeypatch.setattr(diskcache, "CACHE_ROOT", tmp_path)
    folder = tmp_path / "mjcf"
    Mo._compiled_parts.cache_clear()
    yield folder
    Mo._compiled_parts.cache_clear()


def test_cached_text_compiles_the_composed_model(cache, monkeypatch):
    """Two paths agree: the model compiled from the file written by the first build is, byte for byte, the one
    dm_control's own Physics compiles from the composition; the second build never composes."""
    from dm_control import mjcf

    v = load_vehicle("chevrolet_equinox")
    vehicles = (v, v.replace(drivetrain="rwd"))
    reference = mjcf.Physics.from_mjcf_model(Mo.compose(vehicles, 0.0025, 0.0)).model.ptr
    first, _ = Mo._compiled(vehicles, 0.0025, 0.0)
    assert len(list(cache.glob("*.txt"))) == 1
    Mo._compiled_parts.cache_clear()

    def no_composing(*args):
        raise AssertionError("composed again although the text was on disk")

    monkeypatch.setattr(Mo, "compose", no_composing)
    second, layout = Mo._compiled(vehicles, 0.0025, 0.0)
    assert _binary(first) == _binary(second) == _binary(reference)
    assert layout.chassis_body.tolist() == [mujoco.mj_name2id(second, mujoco.mjtObj.mjOBJ_BODY, f"v{i}/chassis")
                                            for i in range(2)]


def test_another_car_or_step_is_another_file(cache):
    v = load_vehicle("chevrolet_equinox")
    Mo._compiled((v,), 0.0025, 0.0)
    Mo._compiled((v.replace(cg_height_m=0.5),), 0.0025, 0.0)
    Mo._compiled((v,), 0.00125, 0.0)
    assert len(list(cache.glob("*.txt"))) == 3
    heights = {m.body_pos[1][2] for m in (Mo._compiled((v,), 0.0025, 0.0)[0],
                                          Mo._compiled((v.replace(cg_height_m=0.5),), 0.0025, 0.0)[0])}
    assert heights == {0.6, 0.5}


def test_a_folder_that_cannot_be_written_is_no_error(cache, tmp_path, monkeypatch):
    from velheal.models import diskcache

    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setattr(diskcache, "CACHE_ROOT", blocker)
    model, _ = Mo._compiled((load_vehicle("chevrolet_equinox"),), 0.0025, 0.0)
    assert model.nbody == 11  # the world, the attachment frame, chassis, 4 carriers, 4 wheels


def test_a_damaged_file_is_composed_again(cache):
    v = load_vehicle("chevrolet_equinox")
    good = _binary(Mo._compiled((v,), 0.0025, 0.0)[0])
    Mo._compiled_parts.cache_clear()
    (path,) = cache.glob("*.txt")
    path.write_text("<mujoco><worldbody><body")  # cut short
    assert _binary(Mo._compiled((v,), 0.0025, 0.0)[0]) == good
    assert path.read_text().endswith("</mujoco>\n")


def test_an_edit_of_the_vehicle_module_is_another_file(cache, monkeypatch):
    """The parts are built from models.vehicle's derived quantities: its source is part of the key."""
    from velheal.models import diskcache
    from velheal.models import vehicle as vehicle_module

    v = load_vehicle("chevrolet_equinox")
    Mo._compiled((v,), 0.0025, 0.0)
    Mo._compiled_parts.cache_clear()
    real = diskcache.source
    monkeypatch.setattr(diskcache, "source",
                        lambda p: real(p) + ("\n# edited" if str(p) == vehicle_module.__file__ else ""))
    Mo._compiled((v,), 0.0025, 0.0)
    assert len(list(cache.glob("*.txt"))) == 2


def test_cars_that_differ_only_in_what_the_step_loop_reads_share_one_model(cache):
    """Tires, friction, steering and drive limits are the step loop's: those cars share one composed and
    compiled model (a calibration varies mostly these); a number the part holds (yaw inertia) is another."""
    v = load_vehicle("chevrolet_equinox")
    tires = v.replace(c_alpha_front_n_per_rad=1.2 * v.c_alpha_front_n_per_rad, steering_ratio=15.0)
    assert tires != v and Mo.part_parameters(tires) == Mo.part_parameters(v)
    first, _ = Mo._compiled((v, v), 0.0025, 0.0)
    assert Mo._compiled((tires, v), 0.0025, 0.0)[0] is first
    heavier = v.replace(yaw_inertia_kgm2=1.1 * v.yaw_inertia_kgm2)
    other, _ = Mo._compiled((heavier, v), 0.0025, 0.0)
    assert other is not first and len(list(cache.glob("*.txt"))) == 2
    assert other.body_inertia[2][2] > first.body_inertia[2][2]
    assert _binary(Mo._compiled((Mo.part_parameters(v),) * 2, 0.0025, 0.0)[0]) == _binary(first)
