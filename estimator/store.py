"""The reference store (CONTRACT section 3): a folder of Parquet plus ``_manifest.json``, never pickled.

Columns: the feature columns of every feature set it holds (by default the thesis's and the default sets for
both targets, so one store serves ``--target vx|vy`` under either configuration), the targets ``vx`` and ``vy``
(m/s) and the provenance ``source`` (original|regen|manifold), ``vehicle``, ``test``, ``mu``. The manifest
records the inputs with content hashes, the row counts before and after reduction, per-column normalisation
bounds (eq. 3.12), per-feature-set correlations and importances (eq. 3.13) of every variant, the feature-set
definitions, content hashes of every data file (by its path inside the store, wherever it lies), the schema
version, and a hash of the manifest itself (``manifest_sha256``). :meth:`ReferenceStore.load` checks all of it and
validates every manifest field it uses (types, finite bounds that are the data's own minimum and maximum,
feature sets as the contract defines them); any mismatch is a :class:`StoreError` naming the file or field.

The store imports nothing of ours but the standard-library-only :mod:`velheal.atomic` (how every file of the
product is written), which sits below every layer.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from velheal.atomic import OutputConflict, file_sha256, new_folder

from .features import (RAW_COLUMNS, FeatureSet, VehicleConstants, feature_columns, get_feature_set, log_arrays,
                       store_columns)
from .importance import VARIANTS, correlation, importance, normalised_importance, spearman_ranks

SCHEMA_VERSION = 1
MANIFEST = "_manifest.json"
DATA_FILE = "part-0.parquet"
TARGETS = ("vx", "vy")
PROVENANCE = ("source", "vehicle", "test", "mu")
SOURCES = ("original", "regen", "manifold")
DEFAULT_STORE_SETS = ("thesis_vx", "thesis_vy", "wheels_vx", "kinematic_vy")


class StoreError(ValueError):
    """A reference store that cannot be used; the message names the store and the problem."""

    def __init__(self, store, problem: str) -> None:
        self.store = str(store)
        self.problem = problem
        super().__init__(f"reference store {self.store}: {problem}")


def _input_record(item) -> dict:
    if isinstance(item, Mapping):
        return {str(k): v for k, v in item.items()}
    p = Path(item)
    return {"path": str(p), "sha256": file_sha256(p)}


class ReferenceStore:
    """Reference rows (features, targets, provenance) with their normalisation bounds and importances.

    Construct with :meth:`build` (from logged tests), :meth:`from_rows` (rows already computed, e.g. reduced by
    the healing package) or :meth:`load`.
    """

    def __init__(self, table: pd.DataFrame, feature_sets: Sequence[str | FeatureSet], *,
                 inputs: Iterable = (), rows_before: int | None = None, name: str = "<memory>",
                 variants: Sequence[str] = VARIANTS, _manifest: Mapping | None = None) -> None:
        self.name = str(name)
        self.feature_sets = {fs.name: fs for fs in (get_feature_set(f) for f in feature_sets)}
        if not self.feature_sets:
            raise StoreError(self.name, "no feature sets")
        self.columns = store_columns(self.feature_sets.values())
        missing = [c for c in (*self.columns, *TARGETS, *PROVENANCE) if c not in table.columns]
        if missing:
            raise StoreError(self.name, f"schema mismatch: missing column(s) {', '.join(missing)}")
        if len(table) == 0:
            raise StoreError(self.name, "is empty (0 rows)")
        numeric = [*self.columns, *TARGETS]
        # column by column (no copied sub-frame, no (n, d) boolean array); F order, as DataFrame.to_numpy gives
        values = np.empty((len(table), len(numeric)), dtype=float, order="F")
        for i, c in enumerate(numeric):
            values[:, i] = table[c].to_numpy(dtype=float)
        finite = [bool(np.isfinite(values[:, i]).all()) for i in range(len(numeric))]
        if not all(finite):
            bad = [c for c, ok in zip(numeric, finite) if not ok]
            raise StoreError(self.name, f"non-finite values in column(s) {', '.join(bad)}")
        bad_sources = set(table["source"].unique()) - set(SOURCES)
        if bad_sources:
            raise StoreError(self.name, f"unknown source value(s) {sorted(map(str, bad_sources))}")
        self.table = table.reset_index(drop=True)
        self._values = {c: values[:, i] for i, c in enumerate(numeric)}
        if _manifest is not None:
            self.manifest = dict(_manifest)
        else:
            self.manifest = self._make_manifest([_input_record(i) for i in inputs],
                                                len(table) if rows_before is None else int(rows_before), variants)

    # --- construction -------------------------------------------------------------------------------------

    @classmethod
    def build(cls, frames: Sequence[pd.DataFrame], vehicles: Sequence[VehicleConstants] | VehicleConstants, *,
              tests: Sequence[str] | None = None, sources: Sequence[str] | str = "original",
              mu: Sequence[float] | float | None = None, feature_sets: Sequence[str | FeatureSet] = DEFAULT_STORE_SETS,
              inputs: Iterable = (), rows_before: int | None = None) -> ReferenceStore:
        """Store of all rows of logged tests (one vehicle, test name, source and friction per frame).

        Features use the true ``vx`` as u and the true previous target (reference data).
        """
        n = len(frames)
        vehicles = [vehicles] * n if isinstance(vehicles, VehicleConstants) else list(vehicles)
        sources = [sources] * n if isinstance(sources, str) else list(sources)
        tests = [f"test{i}" for i in range(n)] if tests is None else list(tests)
        mu = [mu] * n if mu is None or isinstance(mu, (int, float)) else list(mu)
        if not (len(vehicles) == len(sources) == len(tests) == len(mu) == n):
            raise ValueError("ReferenceStore.build: vehicles, tests, sources and mu need one entry per frame")
        parts = [cls.rows_of(df, v, test=t, source=s, mu=m, feature_sets=feature_sets)
                 for df, v, t, s, m in zip(frames, vehicles, tests, sources, mu)]
        if not parts:
            raise StoreError("<memory>", "is empty (no frames)")
        return cls(pd.concat(parts, ignore_index=True), feature_sets, inputs=inputs, rows_before=rows_before)

    @staticmethod
    def rows_of(df: pd.DataFrame, vehicle: VehicleConstants, *, test: str, source: str = "original",
                mu: float | None = None, feature_sets: Sequence[str | FeatureSet] = DEFAULT_STORE_SETS) -> pd.DataFrame:
        """Store rows (all columns) of one logged test."""
        if source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
        for target in TARGETS:
            if target not in df.columns:
                raise ValueError(f"test {test!r}: reference data needs the true {target!r} column")
        missing = [c for c in RAW_COLUMNS if c not in df.columns]
        if missing:
            raise ValueError(f"compute_features: missing column(s) {', '.join(missing)}")
        arrays = log_arrays(df)  # the log's columns taken once for every feature set
        cols: dict[str, np.ndarray] = {}
        for f in feature_sets:
            for c, values in feature_columns(arrays, vehicle, f).items():
                cols.setdefault(c, values)
        cols.update(vx=arrays["vx"], vy=arrays["vy"])
        # the provenance columns in the one constructor call: a sweep run's rows 2.65-2.96 -> 1.75-2.01 ms (measured)
        return pd.DataFrame({**cols, "source": source, "vehicle": vehicle.name, "test": str(test),
                             "mu": float("nan") if mu is None else float(mu)})

    @classmethod
    def from_rows(cls, rows: pd.DataFrame, feature_sets: Sequence[str | FeatureSet] = DEFAULT_STORE_SETS, *,
                  inputs: Iterable = (), rows_before: int | None = None,
                  variants: Sequence[str] = VARIANTS) -> ReferenceStore:
        """Store of rows already computed (and possibly reduced); ``rows_before`` is the count before reduction."""
        return cls(rows, feature_sets, inputs=inputs, rows_before=rows_before, variants=variants)

    def _make_manifest(self, inputs: list[dict], rows_before: int, variants: Sequence[str]) -> dict:
        bounds = {c: [float(self._values[c].min()), float(self._values[c].max())] for c in self.columns}
        corr, imp = {}, {}
        for name, fs in self.feature_sets.items():
            X = self.X(fs)
            y = self._values[fs.target]
            # each set ranked once for every rank variant, each score computed once for both tables
            ranks = spearman_ranks(X, y) if any(v.startswith("spearman") for v in variants) else None
            scores = {v: correlation(X, y, v, ranks=ranks) for v in variants}
            corr[name] = {v: dict(zip(fs.columns, map(float, s))) for v, s in scores.items()}
            imp[name] = {v: dict(zip(fs.columns, map(float, normalised_importance(s)))) for v, s in scores.items()}
        return {
            "schema_version": SCHEMA_VERSION,
            "inputs": inputs,
            "rows_before_reduction": int(rows_before),
            "rows_after_reduction": len(self.table),
            "rows_by_source": {str(k): int(v) for k, v in self.table["source"].value_counts().items()},
            "feature_sets": {n: fs.to_dict() for n, fs in self.feature_sets.items()},
            "columns": {"features": list(self.columns), "targets": list(TARGETS), "provenance": list(PROVENANCE)},
            "normalisation_bounds": bounds,
            "correlations": corr,
            "importances": imp,
        }

    # --- access -------------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.table)

    def feature_set(self, name_or_set: str | FeatureSet) -> FeatureSet:
        """The named set (held by the store, else from the registry) after checking the store has its columns."""
        if isinstance(name_or_set, str):
            fs = self.feature_sets.get(name_or_set) or get_feature_set(name_or_set)
        else:
            fs = name_or_set
        missing = [c for c in fs.columns if c not in self._values]
        if missing:
            raise StoreError(self.name, f"schema mismatch: feature set {fs.name!r} needs column(s) "
                                        f"{', '.join(missing)}; store holds sets {', '.join(self.feature_sets)}")
        return fs

    def X(self, feature_set: str | FeatureSet) -> np.ndarray:
        """Feature matrix (shape (n, d)) in the set's column order, raw units."""
        fs = self.feature_set(feature_set)
        return np.column_stack([self._values[c] for c in fs.columns])

    def y(self, target: str) -> np.ndarray:
        if target not in TARGETS:
            raise ValueError(f"target must be 'vx' or 'vy', got {target!r}")
        return self._values[target]

    def bounds(self, feature_set: str | FeatureSet) -> tuple[np.ndarray, np.ndarray]:
        """Normalisation bounds (min, max), each shape (d,)."""
        fs = self.feature_set(feature_set)
        b = self.manifest["normalisation_bounds"]
        if all(c in b for c in fs.columns):
            return (np.array([b[c][0] for c in fs.columns]), np.array([b[c][1] for c in fs.columns]))
        X = self.X(fs)
        return X.min(axis=0), X.max(axis=0)

    def importances(self, feature_set: str | FeatureSet, variant: str = "pearson") -> np.ndarray:
        """F_i of eq. 3.13 (shape (d,)) for the set's target."""
        fs = self.feature_set(feature_set)
        held = self.manifest["importances"].get(fs.name, {}).get(variant)
        if held is not None and self.feature_sets.get(fs.name) == fs:
            return np.array([held[c] for c in fs.columns])
        return importance(self.X(fs), self.y(fs.target), variant)

    def codes(self, column: str) -> np.ndarray:
        """Integer codes (shape (n,)) of a provenance column."""
        return pd.factorize(self.table[column])[0].astype(np.int64)

    # --- files --------------------------------------------------------------------------------------------

    def write(self, path, inputs: Iterable | None = None) -> Path:
        """Write atomically (a temporary folder renamed into place); an existing store is never overwritten."""
        path = Path(path)
        manifest = dict(self.manifest)
        manifest.pop(MANIFEST_HASH, None)
        if inputs is not None:
            manifest["inputs"] = list(manifest.get("inputs", [])) + [_input_record(i) for i in inputs]
        try:
            with new_folder(path) as tmp:
                self.table.to_parquet(tmp / DATA_FILE, engine="pyarrow", index=False)
                manifest["content"] = {DATA_FILE: file_sha256(tmp / DATA_FILE)}
                manifest = _json_safe(manifest)
                manifest[MANIFEST_HASH] = manifest_sha256(manifest)
                with open(tmp / MANIFEST, "w") as f:
                    json.dump(manifest, f, indent=1, allow_nan=False)
        except OutputConflict as exc:
            raise OutputConflict(f"reference store {exc} (stores are never modified in place)") from None
        self.manifest = manifest
        self.name = str(path)
        return path

    @classmethod
    def load(cls, path, *, verify: bool = True) -> ReferenceStore:
        """Open a store; any problem raises :class:`StoreError` naming the store and what is wrong."""
        path = Path(path)
        if not path.exists():
            raise StoreError(path, "does not exist")
        if not path.is_dir():
            raise StoreError(path, "is not a folder")
        mpath = path / MANIFEST
        if not mpath.is_file():
            raise StoreError(path, f"missing {MANIFEST}")
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise StoreError(path, f"corrupt {MANIFEST}: {e}") from None
        if not isinstance(manifest, dict):
            raise StoreError(path, f"corrupt {MANIFEST}: not a JSON object")
        version = manifest.get("schema_version")
        if version != SCHEMA_VERSION:
            raise StoreError(path, f"schema version {version!r}, this estimator reads {SCHEMA_VERSION}")
        for key in ("feature_sets", "normalisation_bounds", "importances", "content", "rows_after_reduction"):
            if key not in manifest:
                raise StoreError(path, f"schema mismatch: manifest lacks {key!r}")
        _check_manifest_types(path, manifest)
        if MANIFEST_HASH in manifest and manifest[MANIFEST_HASH] != manifest_sha256(manifest):
            raise StoreError(path, f"corrupt {MANIFEST}: its content does not match its {MANIFEST_HASH} "
                                   "(edited by hand?)")
        files = data_files(path)
        listed = manifest["content"]
        for fname in files:
            if fname not in listed:
                raise StoreError(path, f"{fname} is not listed in the manifest (a file added to the store?)")
        for fname in listed:
            if fname not in files:
                raise StoreError(path, ("is empty (no Parquet files): " if not files else "")
                                 + f"{fname} is listed in the manifest but missing")
        if verify:
            for fname in files:
                if file_sha256(path / fname) != listed[fname]:
                    raise StoreError(path, f"corrupt: content hash of {fname} does not match the manifest")
        try:
            table = pd.concat([pd.read_parquet(path / f, engine="pyarrow") for f in files], ignore_index=True)
        except Exception as e:  # pyarrow raises several types for damaged files
            raise StoreError(path, f"corrupt Parquet data: {e}") from None
        # Arrow's allocator keeps the pages of the read (about as large as the table again) for reuse; hand them
        # back, so that they do not add to every later allocation's peak
        import pyarrow as pa

        pa.default_memory_pool().release_unused()
        try:
            sets = [FeatureSet.from_dict(d) for d in manifest["feature_sets"].values()]
        except (KeyError, TypeError, ValueError) as e:
            raise StoreError(path, f"schema mismatch: bad feature-set definition in manifest: {e}") from None
        for key, fs in zip(manifest["feature_sets"], sets):
            if key != fs.name:
                raise StoreError(path, f"manifest field feature_sets.{key}: holds the set named {fs.name!r}")
        if len(table) != manifest["rows_after_reduction"]:
            raise StoreError(path, f"holds {len(table)} rows, manifest says {manifest['rows_after_reduction']}")
        store = cls(table, sets, name=str(path), _manifest=manifest)
        store._check_bounds()
        return store

    def _check_bounds(self) -> None:
        """The manifest's normalisation bounds are the data's own per-column minimum and maximum."""
        b = self.manifest["normalisation_bounds"]
        for c in self.columns:
            if c not in b:
                raise StoreError(self.name, f"manifest field normalisation_bounds.{c} is missing")
            lo, hi = b[c]
            x = self._values[c]
            if not (math.isclose(lo, float(x.min()), rel_tol=1e-9, abs_tol=1e-12)
                    and math.isclose(hi, float(x.max()), rel_tol=1e-9, abs_tol=1e-12)):
                raise StoreError(self.name, f"manifest field normalisation_bounds.{c} = [{lo:.6g}, {hi:.6g}] is "
                                            f"not the data's range [{x.min():.6g}, {x.max():.6g}]")



MANIFEST_HASH = "manifest_sha256"


def manifest_sha256(manifest: Mapping) -> str:
    """SHA-256 of the manifest's canonical JSON (sorted keys, no spaces) without its own hash field."""
    body = {k: v for k, v in manifest.items() if k != MANIFEST_HASH}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
                          .encode()).hexdigest()


def data_files(path: Path) -> list[str]:
    """Every file of a store folder that a Parquet reader would take as data (any depth; names starting with
    ``_`` or ``.`` are skipped, as pyarrow skips them), as POSIX paths relative to the folder."""
    out = []
    for p in sorted(path.rglob("*")):
        rel = p.relative_to(path)
        if any(part.startswith(("_", ".")) for part in rel.parts) or p.is_dir():
            continue
        out.append(rel.as_posix())
    return out


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_manifest_types(path: Path, m: Mapping) -> None:
    """Every manifest field the store uses has the contract's type; the first that does not is named."""
    def bad(field: str, what: str) -> StoreError:
        return StoreError(path, f"manifest field {field}: {what}")

    content = m["content"]
    if not isinstance(content, dict) or not content:
        raise bad("content", "must be a table of data file -> SHA-256")
    for k, v in content.items():
        if not (isinstance(v, str) and len(v) == 64 and all(ch in "0123456789abcdef" for ch in v)):
            raise bad(f"content.{k}", f"must be a SHA-256 hex digest, got {v!r}")
        if Path(k).is_absolute() or ".." in Path(k).parts:
            raise bad(f"content.{k}", "must be a path inside the store")
    sets = m["feature_sets"]
    if not isinstance(sets, dict) or not sets:
        raise bad("feature_sets", "must be a table of feature-set name -> definition")
    for k, d in sets.items():
        if not isinstance(d, dict):
            raise bad(f"feature_sets.{k}", "must be a table (name, target, features, ...)")
        if not isinstance(d.get("features"), list) or not all(isinstance(f, str) for f in d["features"]):
            raise bad(f"feature_sets.{k}.features", "must be a list of feature names")
        if d.get("target") not in TARGETS:
            raise bad(f"feature_sets.{k}.target", f"must be one of {TARGETS}, got {d.get('target')!r}")
    bounds = m["normalisation_bounds"]
    if not isinstance(bounds, dict):
        raise bad("normalisation_bounds", "must be a table of column -> [lower, upper]")
    for k, v in bounds.items():
        if not (isinstance(v, list) and len(v) == 2 and all(_is_number(x) for x in v)):
            raise bad(f"normalisation_bounds.{k}", f"must be [lower, upper] numbers, got {v!r}")
        if not all(math.isfinite(x) for x in v) or v[0] > v[1]:
            raise bad(f"normalisation_bounds.{k}", f"must be finite with lower <= upper, got {v!r}")
    imp = m["importances"]
    if not isinstance(imp, dict):
        raise bad("importances", "must be a table of feature set -> variant -> feature -> F_i")
    for k, variants in imp.items():
        if not isinstance(variants, dict):
            raise bad(f"importances.{k}", "must be a table of variant -> feature -> F_i")
        for var, vals in variants.items():
            if not isinstance(vals, dict) or not all(_is_number(x) and math.isfinite(x) for x in vals.values()):
                raise bad(f"importances.{k}.{var}", "must be a table of feature -> finite number")
    n = m["rows_after_reduction"]
    if not (isinstance(n, int) and not isinstance(n, bool) and n > 0):
        raise bad("rows_after_reduction", f"must be a positive whole number, got {n!r}")
    before = m.get("rows_before_reduction", n)
    if not (isinstance(before, int) and not isinstance(before, bool) and before >= n):
        raise bad("rows_before_reduction", f"must be a whole number >= rows_after_reduction, got {before!r}")
    if not isinstance(m.get("inputs", []), list):
        raise bad("inputs", "must be a list")
    for key in ("correlations", "columns", "rows_by_source"):
        if not isinstance(m.get(key, {}), dict):
            raise bad(key, "must be a table")


def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.generic):
        return _json_safe(obj.item())
    return obj


__all__ = ["DEFAULT_STORE_SETS", "SCHEMA_VERSION", "SOURCES", "ReferenceStore", "StoreError", "data_files", "file_sha256",
           "manifest_sha256"]
