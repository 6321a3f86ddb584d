"""The logged-test format: what is refused, with file, column and row named; round trips."""

import math

import numpy as np
import pandas as pd
import pytest

from velheal.models.logio import LogError, load_vehicle, read_log, read_sidecar, write_log
from velheal.models.vehicle import Vehicle, VehicleError

SIDECAR = """name = "Test car"
mass_kg = 1500.0
yaw_inertia_kgm2 = 2500.0
wheel_radius_m = 0.32
cg_to_front_m = 1.2
cg_to_rear_m = 1.5
track_m = 1.55
steering_ratio = 16.0

[test]
maneuver = "step steer"
mu = 0.8
"""


def _frame(n=80):
    t = np.arange(n) * 0.025
    r = 0.1 * np.sin(t)
    return pd.DataFrame({"t": t, "swa": 0.5 * np.sin(t), "omega_fl": 60.0 + 0 * t, "omega_fr": 60.0 + 0 * t,
                         "omega_rl": 60.0 + 0 * t, "omega_rr": 60.0 + 0 * t, "ax": 0 * t, "ay": 20 * r,
                         "yaw_rate": r, "vx": 19.2 + 0 * t, "vy": 0.01 * r})


def _write(tmp_path, frame, sidecar=SIDECAR, name="run7", fmt="parquet"):
    p = tmp_path / f"{name}.{fmt}"
    if fmt == "csv":
        frame.to_csv(p, index=False)
    else:
        frame.to_parquet(p, index=False)
    if sidecar is not None:
        (tmp_path / f"{name}.vehicle.toml").write_text(sidecar)
    return p


def test_reads_a_valid_log_and_its_sidecar(tmp_path):
    test = read_log(_write(tmp_path, _frame()))
    assert len(test.frame) == 80 and test.vehicle.mass_kg == 1500.0 and test.mu == 0.8
    assert test.test["maneuver"] == "step steer"


def test_csv_is_accepted_on_input(tmp_path):
    test = read_log(_write(tmp_path, _frame(), fmt="csv"))
    assert test.frame.shape[0] == 80


# columns: how the frame is broken, column named in the error, row named (1-based data row)
BAD_FRAMES = [
    (lambda f: f.drop(columns="yaw_rate"), "yaw_rate", None),
    (lambda f: f.assign(ay=f.ay.where(f.index != 11, np.nan)), "ay", 12),
    (lambda f: f.assign(swa=f.swa.where(f.index != 5, 20.0)), "swa", 6),  # degrees for radians
    (lambda f: f.assign(vx=f.vx * 3.6 * 2), "vx", 1),  # kph for m/s, fast
    (lambda f: f.assign(ax=f.ax.where(f.index != 30, 80.0)), "ax", 31),
    (lambda f: f.assign(t=f.t.where(f.index != 40, f.t[38])), "t", 41),
    (lambda f: f.assign(omega_rr=f.omega_rr * 60 / (2 * math.pi) * 10), "omega_rr", 1),  # rpm-like
    (lambda f: f.assign(bank_rad=np.where(f.index == 9, 3.0, 0.05)), "bank_rad", 10),  # a 3 deg bank in degrees
    (lambda f: f.assign(grade_rad=np.where(f.index == 4, np.nan, 0.0)), "grade_rad", 5),
    (lambda f: f.assign(bank_rad="x"), "bank_rad", 1),
]


@pytest.mark.parametrize("breaker,column,row", BAD_FRAMES)
def test_bad_frames_are_refused_naming_file_column_and_row(tmp_path, breaker, column, row):
    p = _write(tmp_path, breaker(_frame()))
    with pytest.raises(LogError) as err:
        read_log(p)
    assert err.value.column == column and err.value.row == row
    assert str(p) in str(err.value) and f"'{column}'" in str(err.value)


def test_a_logged_bank_and_grade_are_read_and_the_lateral_check_expects_their_gravity(tmp_path):
    """ay = u r + g sin(bank) cos(grade): a steady turn on an 8 deg bank passes; the same channels claiming a
    level road do not (ay 2.4 times u r)."""
    f = _frame()
    bank, grade = math.radians(8.0), math.radians(2.0)
    r = 0.05 + 0.005 * np.sin(f.t)
    f = f.assign(yaw_rate=r, ay=f.vx * r + 9.81 * math.sin(bank) * math.cos(grade), vy=0.0 * r,
                 bank_rad=bank, grade_rad=grade)
    test = read_log(_write(tmp_path, f))
    assert test.frame["bank_rad"].iloc[0] == bank
    with pytest.raises(LogError, match="'ay'"):
        read_log(_write(tmp_path, f.drop(columns=["bank_rad", "grade_rad"]), name="level"))


def test_irregular_time_steps_are_refused(tmp_path):
    f = _frame()
    f.loc[50:, "t"] += 0.01
    with pytest.raises(LogError, match="irregular"):
        read_log(_write(tmp_path, f))


def test_other_constant_rate_is_resampled_to_40hz(tmp_path):
    f = _frame(200)
    f["t"] = np.arange(200) * 0.01
    with pytest.warns(UserWarning, match="resampled to 40 Hz"):
        test = read_log(_write(tmp_path, f))
    assert np.allclose(np.diff(test.frame.t), 0.025)


def test_missing_sidecar_is_refused(tmp_path):
    with pytest.raises(LogError, match="sidecar vehicle file is missing"):
        read_log(_write(tmp_path, _frame(), sidecar=None))


@pytest.mark.parametrize("field", ["mass_kg", "steering_ratio", "track_m"])
def test_missing_or_invalid_vehicle_field_is_named(tmp_path, field):
    missing = "\n".join(l for l in SIDECAR.splitlines() if not l.startswith(field))
    with pytest.raises(LogError) as err:
        read_log(_write(tmp_path, _frame(), sidecar=missing))
    assert err.value.column == field
    invalid = SIDECAR.replace(f"{field} = ", f"{field} = -")
    with pytest.raises(LogError) as err:
        read_log(_write(tmp_path, _frame(), sidecar=invalid, name="b"))
    assert err.value.column == field


def test_unreadable_sidecar_is_refused(tmp_path):
    with pytest.raises(LogError, match="unreadable"):
        read_log(_write(tmp_path, _frame(), sidecar="mass_kg = = 3"))


def test_write_then_read_round_trips(tmp_path):
    v = Vehicle.from_mapping({"name": "X", "mass_kg": 1500, "yaw_inertia_kgm2": 2500, "wheel_radius_m": 0.32,
                              "cg_to_front_m": 1.2, "cg_to_rear_m": 1.5, "track_m": 1.55, "steering_ratio": 16})
    p = write_log(tmp_path / "out" / "x.parquet", _frame(), v, test={"mu": 0.5})
    back = read_log(p)
    pd.testing.assert_frame_equal(back.frame, _frame())
    assert back.vehicle == v and back.mu == 0.5
    assert not list((tmp_path / "out").glob(".*tmp"))


def test_presets_carry_table_6_1_exactly():
    # columns: preset, mass, I_z, R_e, a, b, T_w, steering ratio (thesis Table 6.1)
    table = [("e_class", 1860, 2687, 0.40, 1.18, 1.77, 1.57, 20.05),
             ("d_class", 1530, 2355, 0.33, 1.11, 1.67, 1.55, 17.41),
             ("chevrolet_equinox", 2270, 4605, 0.34, 1.42, 1.44, 1.62, 17.40),
             ("c_class", 1830, 3234, 0.33, 1.40, 1.65, 1.60, 17.61),
             ("cadillac_escalade", 2444, 4183, 0.40, 1.45, 1.49, 1.75, 17.77),
             ("c_class_hatchback", 1413, 1537, 0.33, 1.01, 1.89, 1.67, 17.97)]
    for key, m, iz, re_, a, b, tw, sr in table:
        v = load_vehicle(key)
        assert (v.mass_kg, v.yaw_inertia_kgm2, v.wheel_radius_m, v.cg_to_front_m, v.cg_to_rear_m, v.track_m,
                v.steering_ratio) == (m, iz, re_, a, b, tw, sr)


def test_vehicle_from_eight_numbers_derives_everything():
    v = read_sidecar_from_text(SIDECAR)
    optional = {"steer_rate_limit_rad_s"}  # off unless asked for
    for k, val in v.assumptions().items():
        assert k in optional or val is not None, k
    assert v.sprung_mass_kg < v.mass_kg and v.c_alpha_front_n_per_rad > 0


def read_sidecar_from_text(text, tmp=None):
    import tempfile
    from pathlib import Path

    d = Path(tempfile.mkdtemp())
    (d / "v.vehicle.toml").write_text(text)
    return read_sidecar(d / "v.vehicle.toml")[0]


# columns: field, impossible value
IMPOSSIBLE = [("mass_kg", 0.0), ("yaw_inertia_kgm2", -1.0), ("steering_ratio", 1.0), ("wheel_radius_m", 3.0),
              ("cg_to_front_m", float("nan"))]


@pytest.mark.parametrize("field,value", IMPOSSIBLE)
def test_impossible_vehicle_values_are_refused(field, value):
    data = {"name": "X", "mass_kg": 1500, "yaw_inertia_kgm2": 2500, "wheel_radius_m": 0.32,
            "cg_to_front_m": 1.2, "cg_to_rear_m": 1.5, "track_m": 1.55, "steering_ratio": 16}
    data[field] = value
    with pytest.raises(VehicleError) as err:
        Vehicle.from_mapping(data)
    assert err.value.field == field


# --- cross-channel plausibility ------------------------------------------------------------------------------

def _shipped_logs():
    from pathlib import Path

    from velheal.models.logio import data_root

    logs = sorted((data_root() / "logs").glob("*.parquet")) + sorted((data_root() / "real").glob("*.parquet"))
    shared = Path("/work/shared/data/stanford")
    return logs + (sorted(shared.glob("*.parquet")) if shared.is_dir() else [])


@pytest.mark.parametrize("path", _shipped_logs(), ids=lambda p: p.name)
def test_every_shipped_log_clean_or_noisy_passes_the_cross_channel_checks(path):
    from velheal.models.logio import plausibility_problems

    test = read_log(path, require=("t", "swa"))
    assert plausibility_problems(test.frame, test.vehicle) == []


def _copy_shipped(tmp_path, change, name="lat2_step_steer_70kph_noisy"):
    from velheal.models.logio import data_root, sidecar_path

    src = data_root() / "logs" / f"{name}.parquet"
    out = tmp_path / src.name
    change(pd.read_parquet(src)).to_parquet(out, index=False)
    sidecar_path(out).write_text(sidecar_path(src).read_text())
    return out


# how a unit or sign mistake is made, the columns the refusal must name
GENTLE = "lon1_wide_speed_range_noisy"  # yaw rate under 10 deg/s: degrees pass the per-channel limit of 10 rad/s
UNIT_MISTAKES = [
    ("kph", lambda f: f.assign(vx=3.6 * f.vx, vy=3.6 * f.vy), "'vx', 'omega_\\*'"),
    ("yaw rate in degrees", lambda f: f.assign(yaw_rate=np.degrees(f.yaw_rate)), "'ay', 'yaw_rate'", GENTLE),
    ("ay sign swapped", lambda f: f.assign(ay=-f.ay), "'ay', 'yaw_rate'"),
    ("yaw rate sign swapped", lambda f: f.assign(yaw_rate=-f.yaw_rate), "'ay', 'yaw_rate'"),
    ("wheel spin sign swapped", lambda f: f.assign(**{c: -f[c] for c in f.columns if c.startswith("omega_")}),
     "'vx', 'omega_\\*'"),
    ("degrees, no vx or vy logged", lambda f: f.drop(columns=["vx", "vy"]).assign(yaw_rate=np.degrees(f.yaw_rate)),
     "'ay', 'yaw_rate', 'R_e\\*omega'", GENTLE),
]


@pytest.mark.parametrize("mistake", UNIT_MISTAKES, ids=[m[0] for m in UNIT_MISTAKES])
def test_unit_and_sign_mistakes_are_refused_naming_the_columns(tmp_path, mistake):
    _, change, columns, *log = mistake
    path = _copy_shipped(tmp_path, change, *log)
    with pytest.raises(LogError, match=f"columns {columns}.*--trust-log") as err:
        read_log(path, require=("t", "swa"))
    assert str(path) in str(err.value)


def test_a_trusted_log_is_accepted_with_a_warning(tmp_path):
    from velheal.models.logio import PlausibilityWarning

    path = _copy_shipped(tmp_path, lambda f: f.assign(vx=3.6 * f.vx, vy=3.6 * f.vy))
    with pytest.warns(PlausibilityWarning, match="vx is 3.6 times the wheel speed"), \
            pytest.warns(PlausibilityWarning, match="ay is 0.288 times vx"):  # vx*yaw_rate grows with vx
        test = read_log(path, require=("t", "swa"), trust_log=True)
    assert len(test.frame) == len(pd.read_parquet(path))


def test_slip_and_noise_pass_where_the_wheels_do_not_roll(tmp_path):
    """Hard braking locks the wheels (R omega -> 0) while vx stays: those samples are not rolling."""
    def lock_wheels(f):
        f = f.copy()
        locked = f.index % 3 == 0
        for c in ("omega_fl", "omega_fr", "omega_rl", "omega_rr"):
            f.loc[locked, c] = 0.0
        f.loc[locked, "ax"] = -8.0
        return f

    read_log(_copy_shipped(tmp_path, lock_wheels), require=("t", "swa"))


def test_text_in_a_csv_column_names_its_row(tmp_path):
    f = _frame().astype({"t": object})
    f.loc[6, "t"] = "oops"
    with pytest.raises(LogError, match=r"column 't', row 7: value is not a number: 'oops'"):
        read_log(_write(tmp_path, f, fmt="csv"))


def test_a_string_in_the_simulator_table_names_the_field(tmp_path):
    sidecar = SIDECAR.replace("[test]", '[simulator]\nc_alpha_rear_n_per_rad = "fast"\n\n[test]')
    with pytest.raises(LogError, match=r"\[simulator\] key 'c_alpha_rear_n_per_rad' must be a number.*got 'fast'"):
        read_log(_write(tmp_path, _frame(), sidecar=sidecar))


def _pandas_bytes(frame):
    import io

    from velheal.models.logio import dictionary_columns

    buf = io.BytesIO()
    frame.reset_index(drop=True).to_parquet(buf, index=False, use_dictionary=dictionary_columns(frame))
    return buf.getvalue()


def test_parquet_bytes_are_the_bytes_pandas_writes():
    """Two paths agree: the column-wise writer against pandas' to_parquet, on frames with NaN, inf, strings,
    booleans and integers, of two layouts (the second layout and a repeat reuse the cached schema)."""
    from velheal.models.logio import parquet_bytes

    rng = np.random.default_rng(3)
    n = 57
    a = pd.DataFrame({"t": np.arange(n) * 0.025, "vx": rng.normal(20, 3, n), "vy": rng.normal(0, 1, n)})
    a.loc[[4, 9], "vy"] = np.nan
    a.loc[11, "vx"] = np.inf
    a["stop_reason"] = ["", "vy_max"] * 28 + [""]
    a["envelope_inside"] = rng.random(n) > 0.5
    a["n"] = np.arange(n, dtype=np.int64)
    b = a.drop(columns=["n"]).iloc[10:]  # another layout, and an index that does not start at 0
    from velheal.models import logio

    logio._SCHEMAS.clear()
    a_obj = a.assign(stop_reason=a.stop_reason.astype(object))  # numpy object strings beside pandas' str dtype
    for frame in (a, b, a.iloc[::-1], b.assign(extra=1.0), a_obj):
        assert parquet_bytes(frame) == _pandas_bytes(frame)
    assert len(logio._SCHEMAS) == 4  # the column-wise path was taken (a repeated layout reuses its schema)
    cat = a.assign(stop_reason=a.stop_reason.astype("category"))  # an extension dtype: pandas' own path
    assert parquet_bytes(cat) == _pandas_bytes(cat)
    assert pd.read_parquet(__import__("io").BytesIO(parquet_bytes(a))).equals(a)
    assert pd.read_parquet(__import__("io").BytesIO(parquet_bytes(cat))).equals(cat)


@pytest.mark.parametrize("n_rows", [0, 1, 57])
def test_columns_give_the_bytes_of_the_frame_they_make(n_rows):
    """A log written from its columns (a text column as one string for every row) is the file of the frame
    those columns make, byte for byte: with NaN, inf, booleans, integers, empty text and none at all."""
    from velheal.models.logio import parquet_bytes

    rng = np.random.default_rng(n_rows)
    columns = {"t": np.arange(n_rows) * 0.025, "vy": rng.normal(0, 1, n_rows), "ok": rng.random(n_rows) > 0.5,
               "k": np.arange(n_rows, dtype=np.int64), "stop_reason": "vy_max"}
    columns["vy"][:2] = np.nan
    columns["t"][2:3] = np.inf
    for layout in (columns, {**columns, "stop_reason": ""}, {k: v for k, v in columns.items() if k != "stop_reason"},
                   {"stop_reason": "end", **columns}):
        frame = pd.DataFrame(layout)
        assert parquet_bytes(layout) == parquet_bytes(frame) == _pandas_bytes(frame)
    ragged = {**columns, "extra": np.zeros(n_rows + 1)}  # not a frame's columns: refused as pandas refuses it
    with pytest.raises(ValueError):
        parquet_bytes(ragged)


def test_a_logs_channels_are_written_plain_and_its_text_as_a_dictionary():
    """Float channels have as many distinct values as rows: a dictionary only costs time and size there."""
    import io

    import pyarrow.parquet as pq

    from velheal.models.logio import parquet_bytes

    n = 400
    frame = pd.DataFrame({"t": np.arange(n) * 0.025, "vy": np.sin(np.arange(n) * 0.1),
                          "stop_reason": ["vy_max"] * n, "envelope_inside": np.arange(n) % 2 == 0})
    meta = pq.ParquetFile(io.BytesIO(parquet_bytes(frame))).metadata.row_group(0)
    encodings = {meta.column(i).path_in_schema: meta.column(i).encodings for i in range(meta.num_columns)}
    assert not any("DICTIONARY" in e or "PLAIN_DICTIONARY" in e or "RLE_DICTIONARY" in e
                   for c in ("t", "vy") for e in encodings[c])
    assert any("DICTIONARY" in e for e in encodings["stop_reason"])


COLUMNS_WRITER = """
import sys
import numpy as np
from velheal.models import logio

columns = {"t": np.arange(5) * 0.025, "vy": np.array([0.1, np.nan, 0.3, 0.4, 0.5]), "ok": np.arange(5) % 2 == 0,
           "k": np.arange(5, dtype=np.int32), "stop_reason": "end"}
data = logio.parquet_bytes(columns)
print("pandas" in sys.modules, data.hex())
"""


def test_columns_are_written_without_pandas_once_their_schema_is_on_disk(tmp_path):
    """pandas' schema for the columns is made once and kept (``models.diskcache``); a process that then writes
    the same layout never imports pandas, and writes pandas' bytes; a damaged kept schema is made again."""
    import subprocess
    import sys

    script = tmp_path / "writer.py"
    script.write_text(COLUMNS_WRITER)
    env = {**__import__("os").environ, "PYTHONPATH": str(tmp_path)}
    (tmp_path / "sitecustomize.py").write_text(  # the cache of this test only
        "from pathlib import Path\nfrom velheal.models import diskcache\n"
        f"diskcache.CACHE_ROOT = Path({str(tmp_path / 'cache')!r})\n")

    def run():
        done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=120,
                              check=False)
        assert done.returncode == 0, done.stderr
        imported, data = done.stdout.split()
        return imported == "True", bytes.fromhex(data)

    first, second = run(), run()
    frame = pd.DataFrame({"t": np.arange(5) * 0.025, "vy": [0.1, np.nan, 0.3, 0.4, 0.5],
                          "ok": np.arange(5) % 2 == 0, "k": np.arange(5, dtype=np.int32), "stop_reason": "end"})
    assert first == (True, _pandas_bytes(frame)) and second == (False, _pandas_bytes(frame))
    (kept,) = (tmp_path / "cache" / "pandas-schema").iterdir()
    kept.write_text("not a schema")
    assert run() == (True, _pandas_bytes(frame))
