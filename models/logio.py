"""The logged-test format of CONTRACT.md section 1: reading with validation, and atomic writing.

One test is ``<stem>.parquet`` (or ``.csv`` on input) plus ``<stem>.vehicle.toml``. Every refusal raises
``LogError`` naming the file, the column or field, and the first bad row (1-based data row, header excluded).
"""

from __future__ import annotations

import math
import os
import tomllib
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import tomli_w

from velheal.atomic import write_many

from .logformat import (DT, ESTIMATION_COLUMNS, EVALUATION_COLUMNS, LOG_COLUMNS, OMEGA_COLUMNS,  # noqa: F401
                        REGEN_COLUMNS, SAMPLE_RATE_HZ, TILT_COLUMNS, TILT_LIMIT_RAD, WHEELS)
from .vehicle import SIDECAR_FIELDS, Vehicle, VehicleError

if TYPE_CHECKING:  # pandas is imported where a table is read or made: a process that writes logs from
    import pandas as pd  # columns (the sweep's workers) never imports it

# Plausibility limits: values beyond these are how unit mistakes (degrees for radians, kph for m/s) show.
LIMITS = {
    "swa": 4 * math.pi,  # rad
    "vx": 100.0,  # m/s
    "vy": 100.0,
    "ax": 50.0,  # m/s^2
    "ay": 50.0,
    "yaw_rate": 10.0,  # rad/s (573 deg/s)
    "bank_rad": TILT_LIMIT_RAD,
    "grade_rad": TILT_LIMIT_RAD,
}
WHEEL_SPEED_LIMIT_MPS = 100.0  # R_e * omega

# Cross-channel plausibility (every log read). Measured on every shipped log (data/logs clean and noisy, data/real,
# the Stanford run): vx / (R_e omega) where the wheels roll 0.986-1.000; ay against vx r (+ dvy/dt where vy is
# logged) slope 0.695-1.036 (0.70: the 80 kph flick without vy, whose vy-dot is large). Kph for m/s gives 3.6 or
# 0.28, degrees for radians 57 or 0.017, a swapped sign -1: all far outside these bands.
WHEEL_RATIO_BAND = (0.8, 1.25)  # vx / (R_e omega), median over rolling samples (a 20 % error in R_e passes)
LATERAL_SLOPE_BAND = (0.5, 2.0)  # least-squares slope of ay on vx r (+ dvy/dt)
ROLLING_MIN_SPEED_MPS = 3.0
ROLLING_MAX_ABS_AX = 2.0  # m/s^2: harder braking or traction slips the wheels
MIN_EVIDENCE_SAMPLES = 20  # fewer rolling (or cornering) samples than this: the check has nothing to go on
MIN_LATERAL_EXCITATION_MPS2 = 0.5  # |vx r| of a cornering sample


class PlausibilityWarning(UserWarning):
    """A log whose channels disagree with each other, accepted because the caller trusts it (``--trust-log``)."""


class LogError(ValueError):
    """A logged test or its sidecar is refused; the message names file, column/field and row."""

    def __init__(self, file: str | os.PathLike, message: str, column: str | None = None,
                 row: int | None = None):
        where = str(file)
        if column is not None:
            names = [c.strip() for c in column.split(",")]
            where += f": column '{column}'" if len(names) == 1 else ": columns " + ", ".join(f"'{c}'" for c in names)
        if row is not None:
            where += f", row {row}"
        super().__init__(f"{where}: {message}")
        self.file, self.column, self.row = str(file), column, row


@dataclass
class LoggedTest:
    """A logged test: the 40 Hz samples, the vehicle, and the sidecar's ``[test]`` table and other metadata."""

    frame: pd.DataFrame
    vehicle: Vehicle
    test: dict[str, Any] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @property
    def name(self) -> str:
        return self.path.name.removesuffix(".parquet").removesuffix(".csv") if self.path else "test"

    @property
    def mu(self) -> float | None:
        v = self.test.get("mu")
        return float(v) if isinstance(v, (int, float)) else None


def sidecar_path(log_path: str | os.PathLike) -> Path:
    p = Path(log_path)
    stem = p.name
    for suffix in (".parquet", ".csv"):
        stem = stem.removesuffix(suffix)
    return p.with_name(stem + ".vehicle.toml")


def read_sidecar(path: str | os.PathLike) -> tuple[Vehicle, dict[str, Any], dict[str, Any]]:
    """Read ``<stem>.vehicle.toml``: the vehicle, its ``[test]`` table, and the other keys (metadata)."""
    path = Path(path)
    if not path.is_file():
        raise LogError(path, "sidecar vehicle file is missing")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise LogError(path, f"sidecar is unreadable: {exc}") from None
    for f in SIDECAR_FIELDS:
        if f not in data:
            raise LogError(path, "required vehicle field is missing", column=f)
    try:
        vehicle = Vehicle.from_sidecar(data)
    except VehicleError as exc:
        raise LogError(path, str(exc), column=getattr(exc, "field", None)) from None
    test = data.get("test", {})
    if not isinstance(test, dict):
        raise LogError(path, "[test] must be a table", column="test")
    meta = {k: v for k, v in data.items() if k not in ("name", *SIDECAR_FIELDS, "test")}
    return vehicle, dict(test), meta


def _read_table(path: Path) -> pd.DataFrame:
    import pandas as pd

    if not path.is_file():
        raise LogError(path, "file is missing")
    try:
        if path.suffix == ".csv":
            return pd.read_csv(path)
        return pd.read_parquet(path)
    except Exception as exc:  # pyarrow and the csv parser raise many types
        raise LogError(path, f"unreadable as {path.suffix.lstrip('.') or 'parquet'}: {exc}") from None


def validate_frame(frame: pd.DataFrame, path: str | os.PathLike, vehicle: Vehicle | None,
                   require: Iterable[str]) -> None:
    """Refuse missing columns, non-finite or implausible values, and non-increasing time (LogError)."""
    import pandas as pd

    require = list(dict.fromkeys(["t", "swa", *require]))
    for c in require:
        if c not in frame.columns:
            raise LogError(path, "required column is missing", column=c)
    if len(frame) < 2:
        raise LogError(path, f"needs at least 2 rows, has {len(frame)}")
    check = [c for c in (*LOG_COLUMNS, *TILT_COLUMNS) if c in frame.columns]
    for c in check:
        try:
            x = frame[c].to_numpy(dtype=float)
        except (TypeError, ValueError):
            coerced = pd.to_numeric(frame[c], errors="coerce")
            bad = coerced.isna() & frame[c].notna()
            i = int(np.argmax(bad.to_numpy())) if bad.any() else None
            raise LogError(path, "value is not a number" + (f": {frame[c].iloc[i]!r}" if i is not None else ""),
                           column=c, row=None if i is None else i + 1) from None
        bad = ~np.isfinite(x)
        if bad.any():
            i = int(np.argmax(bad))
            raise LogError(path, f"non-finite value {frame[c].iloc[i]!r}", column=c, row=i + 1)
        limit = LIMITS.get(c)
        if limit is not None:
            over = np.abs(x) > limit
            if over.any():
                i = int(np.argmax(over))
                raise LogError(path, f"|{c}| = {abs(x[i]):.4g} exceeds {limit:.4g} SI units "
                               "(degrees for radians or kph for m/s?)", column=c, row=i + 1)
        if c.startswith("omega_") and vehicle is not None:
            over = np.abs(x) * vehicle.wheel_radius_m > WHEEL_SPEED_LIMIT_MPS
            if over.any():
                i = int(np.argmax(over))
                raise LogError(path, f"wheel speed R_e*omega = {abs(x[i]) * vehicle.wheel_radius_m:.4g} m/s "
                               f"exceeds {WHEEL_SPEED_LIMIT_MPS} m/s (rpm or deg/s for rad/s?)",
                               column=c, row=i + 1)
    t = frame["t"].to_numpy(dtype=float)
    dt = np.diff(t)
    if (dt <= 0).any():
        i = int(np.argmax(dt <= 0))
        raise LogError(path, f"time is not strictly increasing ({t[i]} then {t[i + 1]})", column="t", row=i + 2)
    med = float(np.median(dt))
    irregular = np.abs(dt - med) > 1e-3 * med + 1e-9
    if irregular.any():
        i = int(np.argmax(irregular))
        raise LogError(path, f"irregular time step {dt[i]:.6g} s (median {med:.6g} s): constant-rate logs only",
                       column="t", row=i + 2)


def plausibility_problems(frame: pd.DataFrame, vehicle: Vehicle | None) -> list[tuple[str, str]]:
    """Cross-channel checks of a validated frame: ``[(columns, problem), ...]``, empty when the channels agree.

    * vx against the wheel speeds R_e omega (median of the four) where the wheels roll (|R_e omega| > 3 m/s,
      |ax| < 2 m/s^2, the four within 10 % + 0.5 m/s): the median ratio must lie in ``WHEEL_RATIO_BAND``;
    * ay against u r (+ dvy/dt where vy is logged; u is vx, else the wheel speed; + g sin(bank) cos(grade) where
      the road's tilt is logged) over the samples where |u r| > 0.5 m/s^2: the least-squares slope must lie in
      ``LATERAL_SLOPE_BAND`` (ay = vy-dot + u r).

    A check without its channels, or with fewer than ``MIN_EVIDENCE_SAMPLES`` samples to go on, is skipped.
    """
    problems = []
    cols = set(frame.columns)
    u = frame["vx"].to_numpy(dtype=float) if "vx" in cols else None
    u_name = "vx"
    if vehicle is not None and set(OMEGA_COLUMNS) <= cols:
        omega = frame[list(OMEGA_COLUMNS)].to_numpy(dtype=float) * vehicle.wheel_radius_m
        v_wheel = np.median(omega, axis=1)
        spread = omega.max(axis=1) - omega.min(axis=1)
        if u is not None and "ax" in cols:
            rolling = ((np.abs(v_wheel) > ROLLING_MIN_SPEED_MPS)
                       & (np.abs(frame["ax"].to_numpy(dtype=float)) < ROLLING_MAX_ABS_AX)
                       & (spread < 0.1 * np.abs(v_wheel) + 0.5))
            if rolling.sum() >= MIN_EVIDENCE_SAMPLES:
                ratio = float(np.median(u[rolling] / v_wheel[rolling]))
                lo, hi = WHEEL_RATIO_BAND
                if not lo <= ratio <= hi:
                    problems.append(("vx, omega_*", f"vx is {ratio:.3g} times the wheel speed R_e*omega where the "
                                     f"wheels roll ({rolling.sum()} samples; expected {lo}-{hi}): kph for m/s, "
                                     "a swapped sign, or the wrong wheel radius?"))
        if u is None:
            u, u_name = v_wheel, "R_e*omega"
    if u is not None and {"ay", "yaw_rate"} <= cols:
        x = u * frame["yaw_rate"].to_numpy(dtype=float)
        cornering = np.abs(x) > MIN_LATERAL_EXCITATION_MPS2
        if "vy" in cols and len(frame) >= 3:
            x = x + np.gradient(frame["vy"].to_numpy(dtype=float), frame["t"].to_numpy(dtype=float))
        ay = frame["ay"].to_numpy(dtype=float)
        if "bank_rad" in cols:
            grade = frame["grade_rad"].to_numpy(dtype=float) if "grade_rad" in cols else 0.0
            ay = ay - 9.81 * np.sin(frame["bank_rad"].to_numpy(dtype=float)) * np.cos(grade)
        if cornering.sum() >= MIN_EVIDENCE_SAMPLES:
            xs, ys = x[cornering], ay[cornering]
            slope = float(xs @ ys / (xs @ xs))
            lo, hi = LATERAL_SLOPE_BAND
            if not lo <= slope <= hi:
                what = f"{u_name}*yaw_rate" + (" + d(vy)/dt" if "vy" in cols else "")
                problems.append((f"ay, yaw_rate, {u_name}" + (", vy" if "vy" in cols else ""),
                                 f"ay is {slope:.3g} times {what} ({cornering.sum()} cornering samples; expected "
                                 f"{lo}-{hi}): degrees for radians, kph for m/s, or a swapped sign?"))
    return problems


def resample_40hz(frame: pd.DataFrame) -> pd.DataFrame:
    """Linear resampling of every numeric column onto t0 + k * 25 ms (the log's span, end excluded if short)."""
    import pandas as pd

    t = frame["t"].to_numpy(dtype=float)
    n = int(math.floor((t[-1] - t[0]) / DT + 1e-9)) + 1
    tn = t[0] + DT * np.arange(n)
    out = {"t": tn}
    for c in frame.columns:
        if c == "t":
            continue
        if pd.api.types.is_numeric_dtype(frame[c]):
            out[c] = np.interp(tn, t, frame[c].to_numpy(dtype=float))
    return pd.DataFrame(out)


def read_log(path: str | os.PathLike, require: Iterable[str] = ESTIMATION_COLUMNS, *,
             trust_log: bool = False) -> LoggedTest:
    """Read and validate one logged test (Parquet or CSV + sidecar); resample to 40 Hz with a notice.

    Channels that disagree (:func:`plausibility_problems`) are refused (``LogError`` naming the columns), or
    with ``trust_log`` accepted with a :class:`PlausibilityWarning`."""
    path = Path(path)
    if path.suffix not in (".parquet", ".csv"):
        raise LogError(path, "a logged test is a .parquet or .csv file")
    frame = _read_table(path)
    vehicle, test, meta = read_sidecar(sidecar_path(path))
    validate_frame(frame, path, vehicle, require)
    frame = frame.reset_index(drop=True)
    for columns, problem in plausibility_problems(frame, vehicle):
        if not trust_log:
            raise LogError(path, f"{problem} (pass --trust-log to accept it with a warning)", column=columns)
        named = ", ".join(f"'{c.strip()}'" for c in columns.split(","))
        warnings.warn(f"{path}: columns {named}: {problem} (accepted: --trust-log)", PlausibilityWarning,
                      stacklevel=2)
    dt = float(np.median(np.diff(frame["t"].to_numpy(dtype=float))))
    if abs(dt - DT) > 1e-6:
        warnings.warn(f"{path}: sampled at {1 / dt:.4g} Hz, resampled to 40 Hz", stacklevel=2)
        frame = resample_40hz(frame)
    return LoggedTest(frame=frame, vehicle=vehicle, test=test, metadata=meta, path=path)


def sidecar_text(vehicle: Vehicle, test: Mapping[str, Any] | None = None,
                 extra: Mapping[str, Any] | None = None) -> str:
    doc: dict[str, Any] = dict(vehicle.sidecar())
    overrides = vehicle._overrides
    if overrides:
        doc["simulator"] = {k: v for k, v in overrides.items() if v is not None}
    if extra:
        doc.update({k: v for k, v in extra.items() if k not in doc})
    if test:
        doc["test"] = {k: v for k, v in test.items() if v is not None}
    return tomli_w.dumps(doc)


def write_log(path: str | os.PathLike, frame: pd.DataFrame, vehicle: Vehicle,
              test: Mapping[str, Any] | None = None, extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``<stem>.parquet`` and its sidecar atomically (each via a temporary file and a rename).

    The sidecar is renamed into place first, so a Parquet file that exists always has its sidecar.
    """
    write_many(log_files(path, frame, vehicle, test, extra))
    return Path(path)


def log_files(path: str | os.PathLike, frame: pd.DataFrame | Mapping[str, Any], vehicle: Vehicle,
              test: Mapping[str, Any] | None = None, extra: Mapping[str, Any] | None = None
              ) -> list[tuple[Path, bytes]]:
    """The files of a logged test, sidecar first, as ``(path, bytes)`` for ``atomic.write_many`` (which writes
    the logs of a whole batch with one flush); ``write_log`` writes them. ``frame``: a DataFrame or its columns
    (:func:`parquet_bytes`)."""
    path = Path(path)
    if path.suffix != ".parquet":
        raise ValueError(f"{path}: logged tests are written as .parquet")
    return [(sidecar_path(path), sidecar_text(vehicle, test, extra).encode("utf-8")),
            (path, parquet_bytes(frame))]


_SCHEMAS: dict[tuple, Any] = {}


def parquet_bytes(frame: pd.DataFrame | Mapping[str, Any]) -> bytes:
    """The bytes of ``frame.reset_index(drop=True).to_parquet(index=False, use_dictionary=TEXT)``, built from the
    columns' arrays; ``TEXT`` the columns that are not numbers or booleans (:func:`dictionary_columns`).
    ``frame`` may also be the columns themselves, name -> 1-D numpy array of numbers or booleans, or a ``str``
    for a column holding that text in every row: the bytes of ``pd.DataFrame(frame)``'s file, without making it
    (the sweep writes its runs so: 4.7 -> 2.0 ms a run with the frame it would have made, measured).

    Dictionary encoding is kept for text only: on a sweep run's 46 float channels it cost 2.6 of 4.3 ms per file
    and made the file 16 % larger (measured), a float channel having as many distinct values as rows.
    pandas' own conversion costs about 0.3 ms per column in pandas bookkeeping (a sweep run's 48 columns: more
    than its simulation); here each column goes to Arrow once with pandas' null semantics and the schema
    (pandas metadata included) is the one pandas made for the first frame of the same column names, dtypes and
    Arrow types. Frames with attrs or extension dtypes other than pandas' strings take pandas' path.
    """
    if isinstance(frame, Mapping):  # the columns (a DataFrame is no Mapping): written without pandas
        return _columns_parquet_bytes(frame)
    import io

    import pandas as pd
    import pyarrow as pa

    if not isinstance(frame, pd.DataFrame):
        return _columns_parquet_bytes(frame)
    frame = frame.reset_index(drop=True)
    names = list(frame.columns)
    dtypes = list(frame.dtypes)
    if (frame.attrs or len(set(names)) != len(names) or not all(isinstance(c, str) for c in names)
            or not all((isinstance(d, np.dtype) and d.kind in "fibO") or isinstance(d, pd.StringDtype)
                       for d in dtypes)):
        buf = io.BytesIO()
        frame.to_parquet(buf, index=False, use_dictionary=dictionary_columns(frame))
        return buf.getvalue()
    arrays: list[Any] = [None] * len(names)
    by_dtype: dict[np.dtype, list[int]] = {}
    for i, d in enumerate(dtypes):
        if isinstance(d, np.dtype) and d.kind in "fib":
            by_dtype.setdefault(d, []).append(i)
        else:
            col = frame.iloc[:, i]
            arrays[i] = pa.array(col.to_numpy() if isinstance(col.dtype, np.dtype) else col, from_pandas=True)
    for d, cols in by_dtype.items():  # one copy per dtype instead of a Series per column (pandas' bookkeeping)
        block = np.asfortranarray(frame.iloc[:, cols].to_numpy(dtype=d))
        for j, i in enumerate(cols):
            arrays[i] = pa.array(block[:, j], from_pandas=True)
    key = (tuple(names), tuple(map(str, dtypes)), tuple(str(a.type) for a in arrays))
    schema = _SCHEMAS.get(key)
    if schema is None:
        schema = _SCHEMAS.setdefault(key, pa.Table.from_pandas(frame, preserve_index=False).schema)
    return _write_parquet(pa.Table.from_arrays(arrays, schema=schema), dictionary_columns(frame))


def _columns_parquet_bytes(columns: Mapping[str, Any]) -> bytes:
    """:func:`parquet_bytes` of columns (name -> 1-D array of numbers or booleans, or a ``str`` for every row)."""
    import pyarrow as pa

    names = list(columns)
    values = [columns[c] if isinstance(columns[c], str) else np.asarray(columns[c]) for c in names]
    plain = all(isinstance(c, str) for c in names) and all(
        isinstance(v, str) or (v.ndim == 1 and v.dtype.kind in "fib") for v in values)
    lengths = {len(v) for v in values if not isinstance(v, str)} if plain else set()
    if len(lengths) != 1:
        import pandas as pd

        return parquet_bytes(pd.DataFrame(dict(columns)))  # what pandas makes of them (or refuses)
    (n,) = lengths
    key = ("columns", tuple(names), tuple("str" if isinstance(v, str) else v.dtype.str for v in values))
    schema = _SCHEMAS.get(key)
    if schema is None:
        schema = _SCHEMAS.setdefault(key, _pandas_schema(names, values))
    arrays = [_arrow(v, n) for v in values]
    return _write_parquet(pa.Table.from_arrays(arrays, schema=schema),
                          [c for c, v in zip(names, values) if isinstance(v, str)])


def _arrow(values: np.ndarray | str, n: int):
    """A column as Arrow, as ``pa.array(values, from_pandas=True)`` makes it (NaN is null; a ``str`` is that text
    in each of ``n`` rows), from its buffers: ``pa.array`` imports pandas to look at its argument."""
    import pyarrow as pa

    if isinstance(values, str):
        text = values.encode("utf-8")
        offsets = np.arange(n + 1, dtype=np.int32) * len(text)
        return pa.Array.from_buffers(pa.string(), n, [None, pa.py_buffer(offsets), pa.py_buffer(text * n)])
    values = np.ascontiguousarray(values)
    if values.dtype.kind == "b":
        bits = np.packbits(values, bitorder="little")
        return pa.Array.from_buffers(pa.bool_(), n, [None, pa.py_buffer(bits)])
    valid, nulls = None, 0
    if values.dtype.kind == "f":
        nan = np.isnan(values)
        nulls = int(nan.sum())
        if nulls:
            valid = pa.py_buffer(np.packbits(~nan, bitorder="little"))
    return pa.Array.from_buffers(pa.from_numpy_dtype(values.dtype.newbyteorder("=")), n,
                                 [valid, pa.py_buffer(values)], null_count=nulls)


def _pandas_schema(names: list[str], values: list[Any]):
    """The Arrow schema (pandas' metadata included) pandas makes for a frame of these columns, which depends on
    their names and dtypes only; kept on disk (``models.diskcache``, keyed by the pandas and pyarrow versions),
    so that a process writing logs from columns (the sweep's workers) never imports pandas (0.25 s)."""
    import base64
    from importlib.metadata import version

    import pyarrow as pa

    from .diskcache import cached

    def make() -> str:
        import pandas as pd

        schema = pa.Table.from_pandas(pd.DataFrame(dict(zip(names, values))), preserve_index=False).schema
        return base64.b64encode(schema.serialize().to_pybytes()).decode("ascii")

    def load(text: str):
        try:
            return pa.ipc.read_schema(pa.py_buffer(base64.b64decode(text, validate=True)))
        except (ValueError, pa.ArrowException) as exc:  # damaged: made again
            raise ValueError(f"not a schema: {exc}") from None

    dtypes = ["str" if isinstance(v, str) else v.dtype.str for v in values]
    return cached("pandas-schema", [repr(names), repr(dtypes), version("pandas"), pa.__version__], make, load)


def _write_parquet(table, dictionary: list[str]) -> bytes:
    import io

    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(table, buf, compression="snappy", use_dictionary=dictionary)
    return buf.getvalue()


def dictionary_columns(frame: pd.DataFrame) -> list[str]:
    """The columns a log's Parquet file dictionary-encodes: those that are not numbers or booleans."""
    return [str(c) for c, d in frame.dtypes.items() if not (isinstance(d, np.dtype) and d.kind in "fiub")]


def data_root() -> Path:
    """The shipped data folder (``data/`` in the repository, ``velheal.data`` once installed)."""
    return Path(str(resources.files("velheal.data")))


def preset_names() -> list[str]:
    return sorted(p.name.removesuffix(".vehicle.toml") for p in (data_root() / "vehicles").glob("*.vehicle.toml"))


def load_vehicle(name_or_path: str | os.PathLike) -> Vehicle:
    """A preset by key (``chevrolet_equinox``) or display name (``Chevrolet Equinox``), or a sidecar path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.exists():
        return read_sidecar(p)[0]
    key = str(name_or_path).strip().lower().replace(" ", "_").replace("-", "_")
    f = data_root() / "vehicles" / f"{key}.vehicle.toml"
    if not f.is_file():
        raise LogError(str(name_or_path), f"no such vehicle preset; presets: {', '.join(preset_names())}",
                       column="vehicle")
    return read_sidecar(f)[0]


__all__ = [
    "DT",
    "ESTIMATION_COLUMNS",
    "LOG_COLUMNS",
    "OMEGA_COLUMNS",
    "REGEN_COLUMNS",
    "SAMPLE_RATE_HZ",
    "WHEELS",
    "LogError",
    "LoggedTest",
    "PlausibilityWarning",
    "data_root",
    "load_vehicle",
    "plausibility_problems",
    "preset_names",
    "read_log",
    "read_sidecar",
    "resample_40hz",
    "sidecar_path",
    "validate_frame",
    "log_files",
    "dictionary_columns",
    "parquet_bytes",
    "write_log",
]
