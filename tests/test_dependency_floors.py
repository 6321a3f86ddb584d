"""Every declared dependency's lowest admitted version is past its known vulnerabilities (no network: a small
table of advisories, kept by hand; add a row when an advisory concerns a package we declare)."""

import re
import tomllib
from pathlib import Path

import pytest

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"

# package: (first fixed version, advisory)
KNOWN_VULNERABLE = {
    "pyarrow": ("14.0.1", "CVE-2023-47248: arbitrary code execution reading untrusted IPC or Parquet data"),
    "tqdm": ("4.66.3", "CVE-2024-34062: eval of command-line arguments"),
    "scikit-learn": ("1.5.0", "CVE-2024-5206: TfidfVectorizer keeps the stop words it drops (data leak)"),
    "numpy": ("1.22.0", "CVE-2021-41496: buffer overflow in f2py's array_from_pyobj"),
    "scipy": ("1.10.0", "CVE-2023-25399: reference-count leak in Py_FindObjects"),
    "dask": ("2021.10.0", "CVE-2021-42343: distributed's LocalCluster listening on every interface"),
    "setuptools": ("78.1.1", "CVE-2025-47273: path traversal in PackageIndex"),
    "wheel": ("0.38.1", "CVE-2022-40898: ReDoS in the wheel file-name parser"),
}

_REQ = re.compile(r"^\s*([A-Za-z0-9_.\-]+)\s*(\[[^\]]*\])?\s*(.*)$")


def _release(version: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.match(r"\d+(?:\.\d+)*", version).group(0).split("."))


def floor_of(requirement: str) -> tuple[str, str | None]:
    """(normalised package name, lowest version the requirement admits or None when unbounded below)."""
    m = _REQ.match(requirement.split(";")[0])
    name = m.group(1).lower().replace("_", "-")
    floor = None
    for spec in filter(None, (s.strip() for s in m.group(3).split(","))):
        op, ver = re.match(r"(>=|==|~=|>|<=|<|!=)\s*(\S+)", spec).groups()
        if op in (">=", "==", "~=", ">") and (floor is None or _release(ver) > _release(floor)):
            floor = ver
    return name, floor


def vulnerable_floors(requirements) -> list[str]:
    """One line per requirement whose lowest admitted version has a known vulnerability."""
    out = []
    for req in requirements:
        name, floor = floor_of(req)
        if name not in KNOWN_VULNERABLE:
            continue
        fixed, advisory = KNOWN_VULNERABLE[name]
        if floor is None or _release(floor) < _release(fixed):
            out.append(f"{req!r} admits {name} {floor or 'of any version'} (< {fixed}): {advisory}")
    return out


def declared_requirements() -> list[str]:
    doc = tomllib.loads(PYPROJECT.read_text())
    reqs = list(doc["project"]["dependencies"]) + list(doc["build-system"]["requires"])
    for extra in doc["project"].get("optional-dependencies", {}).values():
        reqs += list(extra)
    return reqs


def test_no_declared_floor_admits_a_known_vulnerable_version():
    assert vulnerable_floors(declared_requirements()) == []


@pytest.mark.parametrize("req", ["pyarrow>=14", "pyarrow", "tqdm>=4.66,<5", "setuptools>=68", "wheel",
                                 "dask[distributed]>=2021.9"])
def test_the_check_catches_a_vulnerable_or_missing_floor(req):
    assert len(vulnerable_floors([req])) == 1


@pytest.mark.parametrize("req", ["pyarrow>=14.0.1", "pyarrow>=15,<30", "numpy==2.0.0", "matplotlib>=3.8"])
def test_the_check_passes_a_safe_floor(req):
    assert vulnerable_floors([req]) == []
