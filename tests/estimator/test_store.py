import json

import numpy as np
import pandas as pd
import pytest

from velheal.estimator import ReferenceStore, StoreError
from velheal.estimator.store import DATA_FILE, MANIFEST


def test_store_round_trips_with_the_contract_layout(store, tmp_path):
    path = store.write(tmp_path / "ref")
    table = pd.read_parquet(path)  # CONTRACT section 3: readable as one table
    assert {"vx", "vy", "source", "vehicle", "test", "mu", "prev", "ay_g_lag12", "m_ay"} <= set(table.columns)
    manifest = json.loads((path / MANIFEST).read_text())
    assert {"inputs", "rows_before_reduction", "rows_after_reduction", "normalisation_bounds", "importances",
            "schema_version", "content"} <= set(manifest)
    loaded = ReferenceStore.load(path)
    assert len(loaded) == len(store)
    assert np.array_equal(loaded.X("kinematic_vy"), store.X("kinematic_vy"))
    assert np.array_equal(loaded.importances("thesis_vy"), store.importances("thesis_vy"))
    assert [p.name for p in tmp_path.iterdir()] == ["ref"]  # no temporary folder left


def test_store_records_inputs_and_reduction_counts(store, tmp_path):
    src = tmp_path / "log.parquet"
    src.write_bytes(b"abc")
    reduced = ReferenceStore.from_rows(store.table.iloc[::3], list(store.feature_sets.values()),
                                       rows_before=len(store), inputs=[src])
    m = reduced.manifest
    assert m["rows_before_reduction"] == len(store)
    assert m["rows_after_reduction"] == len(store.table.iloc[::3])
    assert m["inputs"][0]["sha256"] == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


def test_a_store_is_never_overwritten(store, tmp_path):
    store.write(tmp_path / "ref")
    with pytest.raises(FileExistsError):
        store.write(tmp_path / "ref")


def _damage(path, how):
    if how == "missing":
        return path.parent / "nowhere"
    if how == "no manifest":
        (path / MANIFEST).unlink()
    elif how == "corrupt manifest":
        (path / MANIFEST).write_text("{not json")
    elif how == "schema version":
        m = json.loads((path / MANIFEST).read_text())
        m["schema_version"] = 99
        (path / MANIFEST).write_text(json.dumps(m))
    elif how == "corrupt data":
        data = bytearray((path / DATA_FILE).read_bytes())
        data[len(data) // 2] ^= 0xFF
        (path / DATA_FILE).write_bytes(bytes(data))
    elif how == "no data":
        (path / DATA_FILE).unlink()
    return path


# damage, words the message must contain
@pytest.mark.parametrize("how,words", [("missing", "does not exist"), ("no manifest", "missing _manifest.json"),
                                       ("corrupt manifest", "corrupt"), ("schema version", "schema version"),
                                       ("corrupt data", "corrupt"), ("no data", "empty")])
def test_bad_stores_raise_store_error_naming_the_store(store, tmp_path, how, words):
    path = _damage(store.write(tmp_path / "ref"), how)
    with pytest.raises(StoreError, match=words) as err:
        ReferenceStore.load(path)
    assert str(path) in str(err.value)


def test_schema_mismatch_names_the_missing_columns(store):
    with pytest.raises(StoreError, match="schema mismatch.*ay_g"):
        ReferenceStore.from_rows(store.table.drop(columns=["ay_g"]))
    with pytest.raises(StoreError, match="empty"):
        ReferenceStore.from_rows(store.table.iloc[:0])


def test_store_never_unpickles(store, tmp_path, monkeypatch):
    """Writing and loading a store never calls the unpickler; a pickle planted in its folder is refused as an
    unlisted file, unread."""
    import pickle

    path = store.write(tmp_path / "ref")
    assert not any(p.suffix in (".pkl", ".pickle") for p in path.iterdir())

    def refuse(*args, **kwargs):
        raise AssertionError("the store unpickled something")

    for name in ("load", "loads", "Unpickler"):
        monkeypatch.setattr(pickle, name, refuse)
    monkeypatch.setattr(pd, "read_pickle", refuse)
    pd.testing.assert_frame_equal(ReferenceStore.load(path).table, store.table)
    (path / "planted.pkl").write_bytes(b"\x80\x04K\x01.")
    with pytest.raises(StoreError, match="planted.pkl is not listed"):
        ReferenceStore.load(path)


def _edit_manifest(path, edit, *, rehash=False):
    from velheal.estimator.store import MANIFEST_HASH, manifest_sha256

    m = json.loads((path / MANIFEST).read_text())
    edit(m)
    if rehash:
        m.pop(MANIFEST_HASH, None)
    (path / MANIFEST).write_text(json.dumps(m))


def _set_bound(value):
    def edit(m):
        m["normalisation_bounds"]["ay_g"] = value
    return edit


# tampering, whether the manifest's own hash is dropped too (a field check must then catch it), words
TAMPERING = [
    ("data file in a subfolder", None, r"extra/part-9\.parquet is not listed"),
    ("listed file removed", None, r"part-0\.parquet is listed in the manifest but missing"),
    ("bounds edited", False, "does not match its manifest_sha256"),
    ("bounds zeroed", True, r"normalisation_bounds\.ay_g .* is not the data's range"),
    ("bounds inverted", True, r"normalisation_bounds\.ay_g: must be finite with lower <= upper"),
    ("bound a string", True, r"normalisation_bounds\.ay_g: must be \[lower, upper\] numbers"),
    ("content a list", True, "manifest field content: must be a table"),
    ("feature_sets a list", True, "manifest field feature_sets: must be a table"),
    ("rows a string", True, "manifest field rows_after_reduction"),
]


@pytest.mark.parametrize("how,drop_hash,words", TAMPERING, ids=[t[0] for t in TAMPERING])
def test_a_tampered_store_is_refused_naming_the_file_or_field(store, tmp_path, how, drop_hash, words):
    path = store.write(tmp_path / "ref")
    if how == "data file in a subfolder":
        (path / "extra").mkdir()
        store.table.iloc[:50].to_parquet(path / "extra" / "part-9.parquet", index=False)
    elif how == "listed file removed":
        (path / DATA_FILE).rename(path / "_moved.parquet")
    elif how == "bounds edited":
        _edit_manifest(path, _set_bound([0.0, 0.0]))
    elif how == "bounds zeroed":
        _edit_manifest(path, _set_bound([0.0, 0.0]), rehash=drop_hash)
    elif how == "bounds inverted":
        lo, hi = json.loads((path / MANIFEST).read_text())["normalisation_bounds"]["ay_g"]
        _edit_manifest(path, _set_bound([hi, lo]), rehash=drop_hash)
    elif how == "bound a string":
        _edit_manifest(path, _set_bound(["0", "1"]), rehash=drop_hash)
    elif how == "content a list":
        _edit_manifest(path, lambda m: m.update(content=list(m["content"])), rehash=drop_hash)
    elif how == "feature_sets a list":
        _edit_manifest(path, lambda m: m.update(feature_sets=list(m["feature_sets"].values())), rehash=drop_hash)
    elif how == "rows a string":
        _edit_manifest(path, lambda m: m.update(rows_after_reduction=str(m["rows_after_reduction"])),
                       rehash=drop_hash)
    with pytest.raises(StoreError, match=words) as err:
        ReferenceStore.load(path)
    assert str(path) in str(err.value)


def test_an_untouched_store_passes_every_check_and_keeps_its_manifest_hash(store, tmp_path):
    from velheal.estimator.store import MANIFEST_HASH, manifest_sha256

    path = store.write(tmp_path / "ref")
    m = json.loads((path / MANIFEST).read_text())
    assert m[MANIFEST_HASH] == manifest_sha256(m)
    assert len(ReferenceStore.load(path)) == len(store)
    assert ReferenceStore.load(path).manifest == m


def test_files_pyarrow_skips_are_not_data(store, tmp_path):
    path = store.write(tmp_path / "ref")
    (path / ".DS_Store").write_bytes(b"\0")
    (path / "_notes.txt").write_text("hand-written notes")
    assert len(ReferenceStore.load(path)) == len(store)


def test_column_wise_values_are_the_tables_columns_and_a_bad_one_is_named(store):
    for fs in store.feature_sets.values():
        np.testing.assert_array_equal(store.X(fs), store.table[list(fs.columns)].to_numpy(dtype=float))
    np.testing.assert_array_equal(store.y("vy"), store.table["vy"].to_numpy())
    table = store.table.copy()
    col = store.columns[3]
    table.loc[5, col] = np.nan
    with pytest.raises(StoreError, match=f"non-finite values in column\\(s\\) {col}$"):
        ReferenceStore.from_rows(table, list(store.feature_sets.values()))
