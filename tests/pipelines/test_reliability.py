"""What the commands refuse and guarantee (README "Reliability"): outputs never land on inputs or in stores, one
writer per --out, the user's permission bits, demo's --out rule, edge cases refused with exit 2."""

import os
import stat

import pandas as pd
import pytest

from velheal.atomic import exclusive
from velheal.estimator import ReferenceStore
from velheal.models.logio import data_root, sidecar_path
from velheal.pipelines.cli import main


def _mode(p):
    return stat.S_IMODE(os.stat(p).st_mode)


def _one_error_line(capsys, *words):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert all(w in err[0] for w in words), err[0]


# --- outputs never land on inputs or into a store ------------------------------------------------------------

OVERLAPS = [
    ("estimate onto its log", lambda s, l, d: ["estimate", str(l), "--target", "vy", "--method", "kf",
                                               "--out", str(l)], "would write onto the input"),
    ("estimate onto the log's sidecar", lambda s, l, d: ["estimate", str(l), "--target", "vy", "--method", "kf",
                                                         "--out", str(sidecar_path(l))], "onto the input"),
    ("estimate into a store", lambda s, l, d: ["estimate", str(l), "--target", "vy", "--method", "kf",
                                               "--out", str(s / "est.parquet")], "inside the reference store"),
    ("compare into a store", lambda s, l, d: ["compare", str(l), "--method", "kf", "--target", "vy",
                                              "--out", str(s), "--quiet"], "is the reference store"),
    ("regen into a store", lambda s, l, d: ["regen", str(l), "--mu", "0.5", "--out", str(s), "--quiet"],
     "is the reference store"),
    ("sweep into a store", lambda s, l, d: ["sweep", "--out", str(s), "--quiet"], "is the reference store"),
    ("heal into a store's subfolder", lambda s, l, d: ["heal", "--reference", str(s), "--add", str(l.parent),
                                                       "--out", str(s / "healed")], "inside the reference store"),
    ("demo into a store", lambda s, l, d: ["demo", "--out", str(s)], "is the reference store"),
    ("calibrate onto the log's sidecar", lambda s, l, d: ["calibrate", str(l), "--vehicle", str(sidecar_path(l)),
                                                          "--out", str(sidecar_path(l)), "--quiet"],
     "would write onto the input"),
    ("calibrate into a store", lambda s, l, d: ["calibrate", str(l), "--vehicle", "d_class",
                                                "--out", str(s / "car.vehicle.toml"), "--quiet"],
     "inside the reference store"),
]


@pytest.mark.parametrize("argv", [o[1:] for o in OVERLAPS], ids=[o[0] for o in OVERLAPS])
def test_no_command_writes_onto_its_inputs_or_into_a_store(world, tmp_path, capsys, tree_digest, argv):
    root, store, logs = world
    before = tree_digest(root)
    build, words = argv
    assert main(build(store, logs[0], tmp_path)) == 2
    _one_error_line(capsys, words)
    assert tree_digest(root) == before
    ReferenceStore.load(store)


# --- concurrent writers -------------------------------------------------------------------------------------

def test_of_two_writers_of_one_out_the_second_exits_2_with_one_line(world, tmp_path, capsys):
    _, store, logs = world
    out = tmp_path / "healed"
    with exclusive(out):  # another velheal command holds --out
        assert main(["heal", "--reference", str(store), "--add", str(logs[0].parent), "--out", str(out)]) == 2
    _one_error_line(capsys, str(out), "another velheal command is writing it")
    assert not out.exists()


def test_a_store_finished_first_by_another_writer_is_not_replaced(world, tmp_path, capsys, monkeypatch):
    """The loser of a race that got past the start (both saw no --out) is refused at its rename."""
    from velheal.estimator import store as store_module

    _, store, logs = world
    out = tmp_path / "healed"
    real = store_module.new_folder

    def racing(path):
        cm = real(path)
        tmp = cm.__enter__()
        (path).mkdir()  # the other writer's store lands now
        (path / "theirs").write_text("x")
        return _Wrapped(cm, tmp)

    class _Wrapped:
        def __init__(self, cm, tmp):
            self.cm, self.tmp = cm, tmp

        def __enter__(self):
            return self.tmp

        def __exit__(self, *exc):
            return self.cm.__exit__(*exc)

    monkeypatch.setattr(store_module, "new_folder", racing)
    assert main(["heal", "--reference", str(store), "--add", str(logs[0].parent), "--out", str(out)]) == 2
    _one_error_line(capsys, "another writer finished first")
    assert [p.name for p in out.iterdir()] == ["theirs"]
    assert [p.name for p in tmp_path.iterdir()] == ["healed"]  # the loser's temporary folder is gone


# --- permission bits ----------------------------------------------------------------------------------------

def test_every_output_gets_the_users_umask_bits(world, tmp_path):
    _, store, logs = world
    old = os.umask(0o027)
    try:
        assert main(["compare", str(logs[0]), "--method", "kf", "--target", "vy", "--out", str(tmp_path / "cmp"),
                     "--quiet"]) == 0
        assert main(["estimate", str(logs[0]), "--target", "vy", "--method", "kf",
                     "--out", str(tmp_path / "est.parquet")]) == 0
        assert main(["regen", str(logs[0]), "--mu", "0.5", "--out", str(tmp_path / "regen"), "--quiet"]) == 0
        ReferenceStore.load(store).write(tmp_path / "store")
    finally:
        os.umask(old)
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert {"metrics.csv", "metrics.json", "report.html", "est.parquet", "part-0.parquet", "_manifest.json"} <= \
        {p.name for p in files}
    assert any(p.suffix == ".png" for p in files) and any(p.name.endswith(".vehicle.toml") for p in files)
    assert {p.name: oct(_mode(p)) for p in files if _mode(p) != 0o640} == {}
    assert {p.name: oct(_mode(p)) for p in tmp_path.rglob("*") if p.is_dir() and _mode(p) != 0o750} == {}


# --- demo's --out rule ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("what", ["a user's folder", "a file"])
def test_demo_refuses_an_out_that_is_not_its_own_and_touches_nothing(tmp_path, capsys, what):
    out = tmp_path / "mine"
    if what == "a file":
        out.write_text("keep me")
    else:
        out.mkdir()
        (out / "thesis.tex").write_text("keep me")
    assert main(["demo", "--out", str(out), "--quick"]) == 2
    _one_error_line(capsys, str(out))
    assert (out.read_text() if what == "a file" else (out / "thesis.tex").read_text()) == "keep me"


def test_demo_replaces_only_an_earlier_demo_output(tmp_path):
    from velheal.pipelines.demo import MARKER, prepare_out

    out = tmp_path / "demo"
    prepare_out(out)
    assert [p.name for p in out.iterdir()] == [MARKER]
    (out / "stores" / "base").mkdir(parents=True)
    (out / "index.html").write_text("earlier run")
    prepare_out(out)
    assert [p.name for p in out.iterdir()] == [MARKER]
    empty = tmp_path / "empty"
    empty.mkdir()
    prepare_out(empty)
    assert (empty / MARKER).is_file()


# --- plausibility through the commands ----------------------------------------------------------------------

def _kph_log(tmp_path):
    src = data_root() / "logs" / "lat2_step_steer_70kph_noisy.parquet"
    f = pd.read_parquet(src)
    out = tmp_path / "kph.parquet"
    f.assign(vx=3.6 * f.vx, vy=3.6 * f.vy).to_parquet(out, index=False)
    sidecar_path(out).write_text(sidecar_path(src).read_text())
    return out


def test_a_log_in_kph_is_refused_by_estimate_and_accepted_with_trust_log(tmp_path, capsys):
    log = _kph_log(tmp_path)
    argv = ["estimate", str(log), "--target", "vx", "--method", "kf", "--out", str(tmp_path / "e.parquet")]
    assert main(argv) == 2
    _one_error_line(capsys, str(log), "'vx', 'omega_*'", "--trust-log")
    assert not (tmp_path / "e.parquet").exists()
    with pytest.warns(UserWarning, match="accepted: --trust-log"):
        assert main([*argv, "--trust-log"]) == 0


def test_regen_never_writes_a_log_of_no_samples(tmp_path, capsys):
    """A log in kph, trusted anyway: the car starts at 3.6 times its speed and the stop conditions end it at
    once; that is an error naming the stop, and nothing is written."""
    out = tmp_path / "regen"
    with pytest.warns(UserWarning):
        code = main(["regen", str(_kph_log(tmp_path)), "--mu", "0.9", "--out", str(out), "--quiet", "--trust-log"])
    assert code == 2
    _one_error_line(capsys, "stopped at t = 0", "nothing written")
    assert not out.exists() or list(out.iterdir()) == []


# --- edge cases -----------------------------------------------------------------------------------------------

@pytest.fixture
def tiny_store(world, tmp_path):
    _, store, _ = world
    rows = ReferenceStore.load(store).table.iloc[:1]
    return ReferenceStore.from_rows(rows).write(tmp_path / "tiny")


def test_heal_refuses_a_cap_that_keeps_no_added_row(world, tiny_store, tmp_path, capsys):
    _, _, logs = world
    regen = tmp_path / "regen"
    assert main(["regen", str(logs[0]), "--mu", "0.5", "--out", str(regen), "--quiet"]) == 0
    assert main(["heal", "--reference", str(tiny_store), "--add", str(regen), "--out", str(tmp_path / "h")]) == 2
    _one_error_line(capsys, "keeps no added row")
    assert not (tmp_path / "h").exists()


@pytest.mark.parametrize("share", ["inf", "nan", "-0.1"])
def test_heal_refuses_a_share_that_is_no_share_before_reading_any_log(world, tmp_path, capsys, share):
    _, store, _ = world
    assert main(["heal", "--reference", str(store), "--add", str(tmp_path / "none"), "--out", str(tmp_path / "h"),
                 f"--max-added-share={share}"]) == 2
    _one_error_line(capsys, "--max-added-share must be a finite number")
    assert not (tmp_path / "h").exists()


@pytest.mark.parametrize("method", ["nw", "gpr"])
def test_a_store_smaller_than_one_neighbourhood_is_refused(world, tiny_store, tmp_path, capsys, method):
    _, _, logs = world
    assert main(["estimate", str(logs[0]), "--reference", str(tiny_store), "--target", "vy", "--method", method,
                 "--out", str(tmp_path / "e.parquet")]) == 2
    _one_error_line(capsys, "holds 1 rows", "needs at least")
    assert not (tmp_path / "e.parquet").exists()


def test_heal_refuses_a_bad_check_log_or_tolerance_with_nothing_written(world, tmp_path, capsys):
    _, store, logs = world
    regen = tmp_path / "regen"
    assert main(["regen", str(logs[0]), "--mu", "0.5", "--out", str(regen), "--quiet"]) == 0
    broken = tmp_path / "broken.parquet"
    pd.read_parquet(logs[0]).drop(columns=["yaw_rate"]).to_parquet(broken)
    (tmp_path / "broken.vehicle.toml").write_text(logs[0].with_name(logs[0].stem + ".vehicle.toml").read_text())
    assert main(["heal", "--reference", str(store), "--add", str(regen), "--out", str(tmp_path / "h"),
                 "--check-log", str(broken)]) == 2
    _one_error_line(capsys, "broken.parquet", "yaw_rate")
    assert not (tmp_path / "h").exists()
    assert main(["heal", "--reference", str(store), "--add", str(regen), "--out", str(tmp_path / "h"),
                 "--check-log", str(logs[0]), "--check-tolerance", "0.9"]) == 2
    _one_error_line(capsys, "--check-tolerance must be a finite number >= 1")
    assert not (tmp_path / "h").exists()


def test_a_closed_output_pipe_ends_a_command_with_exit_1_and_no_traceback(monkeypatch):
    """`velheal vehicles | head -1`: the reader goes away; the command stops quietly instead of a traceback."""
    import io

    class ClosedPipe(io.TextIOBase):
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

        def fileno(self):
            raise io.UnsupportedOperation("no file descriptor")

    monkeypatch.setattr("sys.stdout", ClosedPipe())
    assert main(["vehicles"]) == 1
