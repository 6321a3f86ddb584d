"""``estimate``, ``compare``, ``heal`` and ``build-reference`` on a small simulated store: outputs, one metrics
code path, inputs never modified, bad input refused with exit 2 and nothing written."""

import json

import numpy as np
import pandas as pd
import pytest

from velheal.estimator import ReferenceStore, evaluate
from velheal.estimator.metrics import kinematic_residual_rms
from velheal.pipelines.cli import main


@pytest.mark.parametrize("method", ["nw", "gpr", "kf", "fused"])
def test_estimate_writes_the_contract_columns(world, tmp_path, method):
    _, store, logs = world
    out = tmp_path / "est.parquet"
    assert main(["estimate", str(logs[0]), "--reference", str(store), "--target", "vy", "--method", method,
                 "--out", str(out)]) == 0
    f = pd.read_parquet(out)
    assert list(f.columns[:7]) == ["t", "estimate", "lower", "upper", "n_ellipsoid", "n_used", "valid"]
    assert len(f) == len(pd.read_parquet(logs[0]))
    assert f["valid"].all()
    if method in ("gpr", "fused"):
        assert (f["upper"] > f["lower"]).all()
    else:
        assert f["lower"].isna().all()
    truth = pd.read_parquet(logs[0])["vy"].to_numpy()
    assert evaluate(truth, f)["rmse"] < 0.3  # a normal lane change of an unseen vehicle


def test_compare_rmse_equals_rmse_of_estimate_output(world, tmp_path):
    _, store, logs = world
    out = tmp_path / "cmp"
    assert main(["compare", *map(str, logs), "--reference", str(store), "--method", "nw", "--method", "kf",
                 "--method", "fused", "--target", "vy", "--out", str(out), "--quiet"]) == 0
    table = pd.read_csv(out / "metrics.csv")
    assert set(table.columns) >= {"log", "method", "reference", "n_points", "total_s", "per_point_ms", "rmse",
                                  "r2", "max_abs_err"}
    assert len(table) == 6  # 2 logs x (nw and fused on one store + kf)
    assert (table[table["method"] == "fused"]["kernel"] == "gpr").all()  # the default kernel, as estimate's
    assert json.loads((out / "metrics.json").read_text())[0]["log"] == table["log"][0]
    # what a user pays once per (method, store) is apart from the cost per estimate, the same on every log
    assert (table["setup_s"] > 0).all() and np.isfinite(table["setup_s"]).all()
    assert (table.groupby(["method", "reference"])["setup_s"].nunique() == 1).all()
    html = (out / "report.html").read_text()
    for img in [p.name for p in (out / "figures").glob("*.png")]:
        assert img in html
    assert "<b>" in html and "sine__all.png" in html  # best per log marked; one overlay figure per log
    for method in ("nw", "kf", "fused"):
        est = tmp_path / f"{method}.parquet"
        assert main(["estimate", str(logs[1]), "--reference", str(store), "--target", "vy", "--method", method,
                     "--out", str(est)]) == 0
        rmse = evaluate(pd.read_parquet(logs[1])["vy"].to_numpy(), pd.read_parquet(est))["rmse"]
        row = table[(table["log"] == "sine") & (table["method"] == method)]
        assert float(row["rmse"].iloc[0]) == pytest.approx(rmse, rel=1e-12)
        # the vy-blind kinematic residual: that of the estimate file, and no larger than its error can make it
        log, f = pd.read_parquet(logs[1]), pd.read_parquet(est)
        kin = kinematic_residual_rms(f["estimate"], log["ay"], log["yaw_rate"], log["vx"])
        assert float(row["kinematic_residual_mps"].iloc[0]) == pytest.approx(kin, rel=1e-12)
        assert kin <= 2 * rmse + kinematic_residual_rms(log["vy"], log["ay"], log["yaw_rate"], log["vx"])
        # the fused rows say which of its two models they rest on (the mean of the file's model_weight)
        weight = float(row["model_weight_mean"].iloc[0])
        if method == "fused":
            assert weight == pytest.approx(float(f["model_weight"].mean()), rel=1e-12) and 0.0 <= weight <= 1.0
        else:
            assert np.isnan(weight)


def test_heal_modes_give_their_documented_stores_and_never_modify_the_inputs(world, tmp_path, tree_digest):
    """``separate``: the base rows unchanged, then the additions reduced on their own and admitted where the base
    is sparse; ``thesis``: the merged rows reduced; ``--reduce-again``: one more reduction of that. Each against
    the library functions."""
    from velheal.healing.admission import AdmissionSettings, admit
    from velheal.healing.reduction import ReductionSettings
    from velheal.healing.reference import addition_rows, reduce_rows

    _, store, logs = world
    regen_dir = tmp_path / "regen"
    assert main(["regen", str(logs[0]), "--mu", "0.4", "--mu", "0.8", "--out", str(regen_dir), "--quiet"]) == 0
    before = tree_digest(store), tree_digest(regen_dir)
    base = ReferenceStore.load(store).table
    added, _ = addition_rows([regen_dir])
    merged = pd.concat([base, added], ignore_index=True)
    reduced = reduce_rows(added, ReductionSettings())
    sparse = reduced[admit(ReferenceStore.load(store), reduced, AdmissionSettings()).admitted]
    expected = {"separate": pd.concat([base, sparse], ignore_index=True),
                "thesis": reduce_rows(merged, ReductionSettings()),
                "thesis_again": reduce_rows(reduce_rows(merged, ReductionSettings()), ReductionSettings())}
    n_kept = len(expected["separate"]) - len(base)
    assert 0 < n_kept <= int(0.2 * len(base))  # below the additions' cap: the cap is not what is tested here
    for name, argv in (("separate", ["--mode", "separate"]), ("thesis", ["--mode", "thesis"]),
                       ("thesis_again", ["--mode", "thesis", "--reduce-again"])):
        out = tmp_path / f"healed_{name}"
        assert main(["heal", "--reference", str(store), "--add", str(regen_dir), "--out", str(out), *argv]) == 0
        healed = ReferenceStore.load(out)
        want = ReferenceStore.from_rows(expected[name]).table
        pd.testing.assert_frame_equal(healed.table.reset_index(drop=True), want.reset_index(drop=True))
        assert healed.manifest["rows_before_reduction"] == len(base) + len(added)
        record = next(i for i in healed.manifest["inputs"] if "heal_mode" in i)
        assert (record["heal_mode"], record["reduce_again"]) == (argv[1], name == "thesis_again")
    pd.testing.assert_frame_equal(ReferenceStore.load(tmp_path / "healed_separate").table.iloc[:len(base)]
                                  .reset_index(drop=True), base.reset_index(drop=True))
    assert (tree_digest(store), tree_digest(regen_dir)) == before


def test_heal_with_sensor_noise_corrupts_the_added_features_not_their_truth(world, tmp_path):
    _, store, logs = world
    regen_dir = tmp_path / "regen"
    assert main(["regen", str(logs[1]), "--mu", "0.6", "--out", str(regen_dir), "--quiet"]) == 0
    tables = {}
    for name, extra in (("clean", []), ("noisy", ["--sensor-noise", "--seed", "3"])):
        out = tmp_path / name
        assert main(["heal", "--reference", str(store), "--add", str(regen_dir), "--out", str(out), *extra]) == 0
        healed = ReferenceStore.load(out)
        tables[name] = healed.table[healed.table["source"] == "regen"].reset_index(drop=True)
        record = next(i for i in healed.manifest["inputs"] if "heal_mode" in i)
        assert (record["sensor_noise"] is None) == (name == "clean")
    clean, noisy = tables["clean"], tables["noisy"]  # each reduced on its own: different rows survive
    truth = set(pd.read_parquet(next(regen_dir.glob("*.parquet")))["vy"])
    assert set(noisy["vy"]) <= truth and set(clean["vy"]) <= truth  # targets are the simulated truth
    assert not np.isin(noisy["ay_g"].to_numpy(), clean["ay_g"].to_numpy()).all()  # the measured channels differ
    assert ReferenceStore.load(tmp_path / "noisy").manifest["inputs"][-1]["sensor_noise"]["seed"] == 3


def _corrupt_store(tmp_path, store):
    import shutil

    bad = tmp_path / "corrupt"
    shutil.copytree(store, bad)
    (bad / "_manifest.json").write_text("{not json")
    return bad


# columns: argv builder (tmp_path, store, logs) -> argv, text expected in the message
BAD_COMMANDS = [
    (lambda d, s, l: ["estimate", str(l[0]), "--reference", str(d / "missing"), "--target", "vy", "--method", "nw",
                      "--out", str(d / "o.parquet")], "does not exist"),
    (lambda d, s, l: ["estimate", str(l[0]), "--reference", str(_corrupt_store(d, s)), "--target", "vy",
                      "--method", "gpr", "--out", str(d / "o.parquet")], "corrupt"),
    (lambda d, s, l: ["estimate", str(l[0]), "--target", "vy", "--method", "nw", "--out", str(d / "o.parquet")],
     "--reference"),
    (lambda d, s, l: ["compare", str(l[0]), str(d / "nolog.parquet"), "--reference", str(s), "--method", "nw",
                      "--target", "vy", "--out", str(d / "o")], "file is missing"),
    (lambda d, s, l: ["heal", "--reference", str(s), "--add", str(d / "nodir"), "--out", str(d / "o")],
     "must be a folder"),
    (lambda d, s, l: ["heal", "--reference", str(s), "--add", str(l[0].parent), "--out", str(s)], "already exists"),
    (lambda d, s, l: ["build-reference", "--out", str(s)], "already exists"),
    (lambda d, s, l: ["estimate", str(l[0]), "--reference", str(s), "--target", "vy", "--method", "kf",
                      "--kinematic-feedback", "0.5", "--out", str(d / "o.parquet")], "--method nw/gpr --target vy"),
    (lambda d, s, l: ["estimate", str(l[0]), "--reference", str(s), "--target", "vx", "--method", "nw",
                      "--kinematic-feedback", "0.5", "--out", str(d / "o.parquet")], "--method nw/gpr --target vy"),
]


@pytest.mark.parametrize("argv,message", BAD_COMMANDS)
def test_bad_input_exits_2_and_writes_nothing(world, tmp_path, capsys, argv, message, tree_digest):
    _, store, logs = world
    args = argv(tmp_path, store, logs)
    before = tree_digest(store)
    assert main(args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and not (tmp_path / "o.parquet").exists()
    assert tree_digest(store) == before


def test_log_missing_a_channel_is_refused_by_estimate(world, tmp_path, capsys):
    _, store, logs = world
    f = pd.read_parquet(logs[0]).drop(columns="yaw_rate")
    bad = tmp_path / "bad.parquet"
    f.to_parquet(bad)
    (tmp_path / "bad.vehicle.toml").write_text(logs[0].with_name("slc.vehicle.toml").read_text())
    assert main(["estimate", str(bad), "--reference", str(store), "--target", "vy", "--method", "kf",
                 "--out", str(tmp_path / "o.parquet")]) == 2
    assert "column 'yaw_rate'" in capsys.readouterr().err
    assert not (tmp_path / "o.parquet").exists()


def test_kf_needs_no_store_and_tracks_a_gentle_test(world, tmp_path):
    _, _, logs = world
    out = tmp_path / "kf.parquet"
    assert main(["estimate", str(logs[1]), "--target", "vx", "--method", "kf", "--out", str(out)]) == 0
    f = pd.read_parquet(out)
    vx = pd.read_parquet(logs[1])["vx"].to_numpy()
    assert np.sqrt(np.mean((f["estimate"].to_numpy() - vx) ** 2)) < 0.2


def test_estimate_and_compare_summarise_invalid_samples(world, tmp_path, monkeypatch, capsys):
    """A failing estimate is flagged in the file (valid false, its reason) and counted at the end of the run."""
    import velheal.estimator.core as core

    _, store, logs = world
    real, calls = core.nw_tree_step, []

    def failing(*args):
        calls.append(1)
        if len(calls) % 50 == 0:
            raise ZeroDivisionError("planted")
        return real(*args)

    monkeypatch.setattr(core, "nw_tree_step", failing)
    out = tmp_path / "est.parquet"
    assert main(["estimate", str(logs[0]), "--reference", str(store), "--target", "vy", "--method", "nw",
                 "--out", str(out)]) == 0
    f = pd.read_parquet(out)
    bad = f[~f["valid"]]
    assert len(bad) > 0 and (bad["reason"] == "ZeroDivisionError: planted").all() and (f["reason"][f["valid"]] == "").all()
    assert f"{len(bad)} of {len(f)} samples invalid: ZeroDivisionError: planted ({len(bad)})" in capsys.readouterr().err
    assert main(["compare", str(logs[0]), "--reference", str(store), "--method", "nw", "--method", "kf",
                 "--target", "vy", "--out", str(tmp_path / "cmp"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "__nw__" in err and "samples invalid: ZeroDivisionError: planted" in err and "__kf__" not in err


TIMED = ["total_s", "per_point_ms", "setup_s"]


def test_compare_in_parallel_processes_writes_what_one_process_writes(world, tmp_path, tree_digest):
    """The estimators spread over two worker processes (store by store, each loaded once per worker): every
    estimate and metric the same numbers and every figure the same bytes as one process gives; only the
    measured times differ."""
    import shutil

    from velheal.pipelines.compare import StoreHandle, compare, load_inputs

    _, store, logs = world
    other = tmp_path / "other"
    shutil.copytree(store, other)
    tables = {}
    for workers in (1, 2):  # the parallel parent keeps only handles of the stores (their tables stay on disk)
        inputs = load_inputs(logs[:1], [store, other], "vy", keep_stores=workers == 1)
        assert all(isinstance(s, StoreHandle) != (workers == 1) for _, s in inputs.stores)
        tables[workers] = compare(inputs, ("nw", "gpr", "kf", "fused"), "vy", tmp_path / f"w{workers}",
                                  progress=False, workers=workers)
    with pytest.raises(ValueError, match="needs the stores loaded"):
        compare(inputs, ("nw",), "vy", tmp_path / "w0", progress=False, workers=1)
    assert len(tables[1]) == 2 + 2 + 1 + 2
    pd.testing.assert_frame_equal(tables[1].drop(columns=TIMED), tables[2].drop(columns=TIMED))
    one, two = tree_digest(tmp_path / "w1"), tree_digest(tmp_path / "w2")
    assert set(one) == set(two) and len(one) > 15
    figures = [k for k in one if k.endswith(".png")]
    assert len(figures) > 10 and all(one[k] == two[k] for k in figures)
    for k in (k for k in one if k.endswith(".parquet")):  # the file's metadata holds its measured elapsed_s
        a, b = (pd.read_parquet(tmp_path / f"w{w}" / k) for w in (1, 2))
        pd.testing.assert_frame_equal(a, b)
        assert a.attrs.get("failures") == b.attrs.get("failures")
    read = {w: pd.read_csv(tmp_path / f"w{w}" / "metrics.csv") for w in (1, 2)}
    pd.testing.assert_frame_equal(read[1].drop(columns=TIMED), read[2].drop(columns=TIMED))


@pytest.fixture(scope="module")
def false_healed(world):
    """A "healed" store whose rows say 2.5x the vy: never the better one for the kinematics."""
    root, store, _ = world
    path = root / "false_healed"
    if not path.exists():
        rows = ReferenceStore.load(store).table.copy()
        rows["vy"] *= 2.5
        ReferenceStore.from_rows(rows).write(path)
    return path


def test_estimate_with_healed_stores_tells_which_store_each_sample_used(world, false_healed, tmp_path, capsys):
    _, store, logs = world
    out = tmp_path / "est.parquet"
    args = ["estimate", str(logs[0]), "--reference", str(store), "--target", "vy", "--method", "nw",
            "--out", str(out)]
    assert main([*args, "--healed", str(false_healed)]) == 0
    assert "samples estimated on each store" in capsys.readouterr().out
    f = pd.read_parquet(out)
    assert {"store", "kinematic_ms_base", "kinematic_ms_chosen"} <= set(f.columns)
    assert main(args[:-1] + [str(tmp_path / "base.parquet")]) == 0
    alone = pd.read_parquet(tmp_path / "base.parquet")
    truth = pd.read_parquet(logs[0])["vy"].to_numpy()
    assert evaluate(truth, f)["rmse"] <= 1.01 * evaluate(truth, alone)["rmse"]


@pytest.mark.parametrize(("method", "target"), [("kf", "vy"), ("kf", "vx"), ("nw", "vx")])
def test_healed_stores_are_refused_where_there_is_no_kinematic_choice(world, tmp_path, capsys, method, target):
    _, store, logs = world
    out = tmp_path / "est.parquet"
    code = main(["estimate", str(logs[0]), "--reference", str(store), "--healed", str(store), "--target", target,
                 "--method", method, "--out", str(out)])
    assert code == 2
    assert "--healed" in capsys.readouterr().err
    assert not out.exists()


def test_compare_arbitrated_rows_equal_estimate_with_healed(world, false_healed, tmp_path):
    """compare --arbitrate makes its rows from the two stores' estimates; estimate --healed runs the arbiter's
    stream: the same numbers by two paths."""
    _, store, logs = world
    out = tmp_path / "cmp"
    assert main(["compare", *map(str, logs), "--reference", str(store), "--reference", str(false_healed),
                 "--method", "nw", "--target", "vy", "--arbitrate", "--quiet", "--out", str(out)]) == 0
    table = pd.read_csv(out / "metrics.csv")
    arb = table[table["kernel"] == "arb"]
    assert len(arb) == len(logs) and set(arb["reference"]) == {false_healed.name}
    for log in logs:
        est = tmp_path / f"{log.stem}.parquet"
        assert main(["estimate", str(log), "--reference", str(store), "--healed", str(false_healed),
                     "--method", "nw", "--target", "vy", "--out", str(est)]) == 0
        a = pd.read_parquet(out / "estimates" / f"{log.stem}__nw-arb__{false_healed.name}.parquet")
        pd.testing.assert_frame_equal(a, pd.read_parquet(est))
        base = table[(table["log"] == log.stem) & (table["reference"] == store.name) & (table["method"] == "nw")]
        assert float(arb.loc[arb["log"] == log.stem, "rmse"].iloc[0]) <= 1.01 * float(base["rmse"].iloc[0])


def test_compare_arbitrate_needs_a_base_and_a_healed_store(world, tmp_path, capsys):
    _, store, logs = world
    assert main(["compare", str(logs[0]), "--reference", str(store), "--method", "nw", "--target", "vy",
                 "--arbitrate", "--quiet", "--out", str(tmp_path / "cmp")]) == 2
    assert "--arbitrate" in capsys.readouterr().err


def test_the_command_line_default_fused_kernel_is_the_librarys():
    """The parser names the fused filter's default kernel literally (it imports no estimator)."""
    from velheal.estimator.fused import DEFAULT_KERNEL, FusedEstimator
    from velheal.pipelines.cli import FUSED_KERNEL, build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["estimate"]
    assert next(a.default for a in sub._actions if a.dest == "kernel") == FUSED_KERNEL == DEFAULT_KERNEL
    assert FusedEstimator().kernel == DEFAULT_KERNEL


def test_estimate_fused_with_a_healed_store_of_false_rows_stays_with_the_base(world, false_healed, tmp_path):
    _, store, logs = world
    args = ["estimate", str(logs[0]), "--reference", str(store), "--target", "vy", "--method", "fused"]
    assert main([*args, "--healed", str(false_healed), "--out", str(tmp_path / "arb.parquet")]) == 0
    assert main([*args, "--out", str(tmp_path / "base.parquet")]) == 0
    truth = pd.read_parquet(logs[0])["vy"].to_numpy()
    arb, base = (evaluate(truth, pd.read_parquet(tmp_path / f))["rmse"] for f in ("arb.parquet", "base.parquet"))
    assert arb <= 1.05 * base


@pytest.mark.parametrize(("figures", "pngs"), [("overlay", "one per log"), ("none", "none")])
def test_compare_figures_option_draws_less_and_changes_no_metric(world, tmp_path, figures, pngs):
    """``--figures overlay`` draws one overlay per log and ``none`` no figure at all; the metrics and the estimate
    files are those of the full comparison."""
    _, store, logs = world
    runs = {}
    for kind in ("all", figures):
        out = tmp_path / kind
        assert main(["compare", *map(str, logs), "--reference", str(store), "--method", "nw", "--method", "kf",
                     "--target", "vy", "--out", str(out), "--quiet", "--figures", kind]) == 0
        runs[kind] = out
    drawn = sorted(p.name for p in (runs[figures] / "figures").glob("*.png"))
    if pngs == "none":
        assert drawn == []
    else:
        assert drawn == sorted(f"{name}__all.png" for name in pd.read_csv(runs["all"] / "metrics.csv")["log"].unique())
    assert len(list((runs["all"] / "figures").glob("*.png"))) > len(drawn)
    a, b = (pd.read_csv(runs[k] / "metrics.csv").drop(columns=TIMED) for k in ("all", figures))
    pd.testing.assert_frame_equal(a, b)
    for f in (runs["all"] / "estimates").glob("*.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(f), pd.read_parquet(runs[figures] / "estimates" / f.name))
    html = (runs[figures] / "report.html").read_text()
    assert all(name in html for name in drawn)
