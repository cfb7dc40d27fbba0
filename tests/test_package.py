"""What ``import bwim`` gives a user: every exported name exists and says what it is."""
import inspect
from pathlib import Path
import tomllib

import pytest

import bwim

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", bwim.__all__)
def test_every_exported_name_exists_and_has_a_docstring(name):
    obj = getattr(bwim, name)
    doc = (obj.__doc__ or "").strip()          # a class's own, not inherited
    if inspect.isclass(obj):                   # nor the signature a dataclass writes without one
        assert not doc.startswith(f"{obj.__name__}("), f"bwim.{name} has no docstring"
    assert doc, f"bwim.{name} has no docstring"


def test_the_exports_cover_the_data_flow():
    needed = {"load_problem", "Problem", "simulate", "read_measurements", "Record", "identify",
              "Estimate", "SolveError", "calibrate", "Calibration", "InfluenceLines",
              "closed_form_influence_lines", "fe_influence_lines", "read_influence_lines",
              "classify_cost323", "explain"}
    assert needed <= set(bwim.__all__)
    assert len(set(bwim.__all__)) == len(bwim.__all__)


def test_version_is_the_package_version():
    with (ROOT / "pyproject.toml").open("rb") as fh:
        assert bwim.__version__ == tomllib.load(fh)["project"]["version"]
