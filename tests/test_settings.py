"""Every estimator setting is reachable from the problem file, the command line and the API, and a
key that is not a setting is refused on every path (in the spirit of python-control's kwargs_test).

The tests walk the settings dataclasses' fields: a new field needs a sample value below
(``SAMPLES``) and either a command-line flag (:data:`bwim.cli.identify._OPTIONS`) or an entry in
``NO_FLAG`` saying why it has none, or these tests fail.
"""
from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pytest

import bwim
from bwim import cli
from bwim.cli import build_parser
from bwim.cli.identify import _OPTIONS, estimator_options
from bwim.estimators import settings as S
from bwim.problem import IdentificationSettings, problem_from_dict

ROOT = Path(__file__).resolve().parent.parent
REF_PATH = ROOT / "problems" / "reference.toml"
CLASSES = (S.StaticSettings, S.DPSettings, S.MHESettings, S.LFMSettings)

# a valid value that is not the default, and the value the settings hold for it
SAMPLES = {
    (S.StaticSettings, "solver"): ("sqpmethod", "sqpmethod"),
    (S.StaticSettings, "weight_cap"): (2.5e5, 2.5e5),
    (S.StaticSettings, "bounds"): ([0.0, 2.0e5], (0.0, 2.0e5)),
    (S.StaticSettings, "influence_lines"): ("closed-form", "closed-form"),
    (S.StaticSettings, "weights"): ([1.0, 2.0, 1.0], (1.0, 2.0, 1.0)),
    (S.StaticSettings, "qpsol"): ("osqp", "osqp"),
    (S.StaticSettings, "solver_options"): ({"ipopt": {"max_iter": 50}}, {"ipopt": {"max_iter": 50}}),
    (S.MethodTwoSettings, "regularization"): (1e-3, 1e-3),
    (S.MethodTwoSettings, "lambda_grid"): ([1.0, 1e-4, 1e-3, 1e-2, 1e-1], (1e-4, 1e-3, 1e-2, 1e-1, 1.0)),
    (S.MethodTwoSettings, "modes"): (6, 6),
    (S.MethodTwoSettings, "static_correction"): (False, False),
    (S.MethodTwoSettings, "load_position"): ("start", "start"),
    (S.MethodTwoSettings, "coordinates"): ("nodal", "nodal"),
    (S.DPSettings, "usc_tolerance"): (1e-6, 1e-6),
    (S.DPSettings, "usc_max_iterations"): (50, 50),
    (S.DPSettings, "usc_acceleration"): ("none", "none"),
    (S.MHESettings, "window"): (40, 40),
    (S.MHESettings, "step"): (5, 5),
    (S.MHESettings, "solver"): ("qpoases", "qpoases"),
    (S.MHESettings, "mhe_regularization"): ("tikhonov", "tikhonov"),
    (S.MHESettings, "arrival_cost"): (False, False),
    (S.MHESettings, "nonnegative"): (True, True),
    (S.MHESettings, "load_cap"): (3.0e5, 3.0e5),
    (S.MHESettings, "rate_penalty"): (2.0, 2.0),
    (S.MHESettings, "formulation"): ("condensed", "condensed"),
    (S.MHESettings, "solver_options"): ({"osqp": {"max_iter": 100}}, {"osqp": {"max_iter": 100}}),
    (S.LFMSettings, "modes"): (4, 4),
    (S.LFMSettings, "static_correction"): (False, False),
    (S.LFMSettings, "load_position"): ("start", "start"),
    (S.LFMSettings, "coordinates"): ("nodal", "nodal"),
    (S.LFMSettings, "components"): (["resonant", "resonant", "matern52"], ("resonant", "resonant", "matern52")),
    (S.LFMSettings, "sharing"): ("per-axle", "per-axle"),
    (S.LFMSettings, "frequency_bounds"): ([[1.0, 5.0], [8.0, 20.0]], ((1.0, 5.0), (8.0, 20.0))),
    (S.LFMSettings, "damping_bounds"): ([0.01, 0.5], (0.01, 0.5)),
    (S.LFMSettings, "length_bounds"): ([0.01, 1.0], (0.01, 1.0)),
    (S.LFMSettings, "sigma_bounds"): ([1e-3, 0.5], (1e-3, 0.5)),
    (S.LFMSettings, "noise_bounds"): ([1e-3, 0.3], (1e-3, 0.3)),
    (S.LFMSettings, "starts"): (2, 2),
    (S.LFMSettings, "weight_prior_std"): (2.0e6, 2.0e6),
    (S.LFMSettings, "hyperparameters"): ([5.0, 0.1, 1e3, 15.0, 0.2, 5e2, 1e3, 1e3, 1e3],
                                         (5.0, 0.1, 1e3, 15.0, 0.2, 5e2, 1e3, 1e3, 1e3)),
}

# bwim identify flag (argparse) for a field: --lambda sets regularization, --influence-lines ...
FLAG_OF = {"solver": "--solver", "influence_lines": "--influence-lines", "regularization": "--lambda",
           "modes": "--modes", "window": "--window"}
# the fields without a flag, and why: set them in the problem file's [identification] table, or
# as options of bwim.identify / the estimators
NO_FLAG = {
    "weight_cap": "a property of the bridge and its traffic: the problem file's",
    "bounds": "a pair of numbers or of per-axle lists: the problem file's",
    "weights": "a matrix over the sensors: the problem file's",
    "qpsol": "solver tuning inside sqpmethod, set once: the problem file's",
    "solver_options": "a table of solver options: the problem file's",
    "lambda_grid": "a list of lambdas: the problem file's",
    "static_correction": "a modelling choice validated once per bridge: the problem file's",
    "load_position": "a modelling choice validated once per bridge: the problem file's",
    "coordinates": "a numerical choice (same answers to round-off): the problem file's",
    "usc_tolerance": "iteration control of USC: the problem file's",
    "usc_max_iterations": "iteration control of USC: the problem file's",
    "usc_acceleration": "iteration control of USC: the problem file's",
    "step": "solver scheduling of the MHE, tuned with the window: the problem file's",
    "mhe_regularization": "the MHE's formulation, chosen once: the problem file's",
    "arrival_cost": "the MHE's formulation, chosen once: the problem file's",
    "nonnegative": "the MHE's bounds, chosen once: the problem file's",
    "load_cap": "the MHE's bounds, chosen once: the problem file's",
    "rate_penalty": "the MHE's formulation, chosen once: the problem file's",
    "formulation": "solver tuning (each solver has its default): the problem file's",
    "components": "the latent force model's prior, a list: the problem file's",
    "sharing": "the latent force model's prior, chosen once: the problem file's",
    "frequency_bounds": "pairs of bounds of the prior's frequencies: the problem file's",
    "damping_bounds": "bounds of the prior's hyperparameters: the problem file's",
    "length_bounds": "bounds of the prior's hyperparameters: the problem file's",
    "sigma_bounds": "bounds of the prior's hyperparameters: the problem file's",
    "noise_bounds": "bounds of the noise's hyperparameters: the problem file's",
    "starts": "optimiser control of the hyperparameter fit: the problem file's",
    "weight_prior_std": "the static weights' diffuse prior, set once: the problem file's",
    "hyperparameters": "a list of fixed hyperparameters: the problem file's",
}
EXPLAIN_FLAGS = {"solver", "modes", "window"}


def sample(cls, name):
    for klass in cls.__mro__:
        if (klass, name) in SAMPLES:
            return SAMPLES[(klass, name)]
    raise AssertionError(f"tests/test_settings.py: give {cls.__name__}.{name} a sample value in SAMPLES")


def cases():
    """(method, settings class, field) for every field of every method."""
    return [(m, cls, f.name) for m, cls in S.SETTINGS.items() for f in dataclasses.fields(cls)]


def problem_with(ident: dict):
    data = tomllib.loads(REF_PATH.read_text())
    data["identification"] = ident
    return problem_from_dict(data, source=REF_PATH)


def as_held(value):
    return tuple(value) if isinstance(value, list) else value


REF = problem_with({})


# ---------------------------------------------------------------------------- the inventory
def test_every_field_has_a_sample_a_documentation_and_a_flag_or_a_reason_for_none():
    names = set()
    for cls in CLASSES:
        doc = cls.__doc__
        for f in dataclasses.fields(cls):
            sample(cls, f.name)
            owner = next(k for k in cls.__mro__ if f.name in k.__dict__.get("__annotations__", {}))
            assert f"{f.name} :" in owner.__doc__ or f"{f.name} :" in doc, f"{cls.__name__}.{f.name} undocumented"
            assert "unit" in f.metadata
            names.add(f.name)
    flagged = set(_OPTIONS.values())
    assert flagged == set(FLAG_OF)
    assert not flagged & set(NO_FLAG), "a field with a flag is listed as having none"
    assert flagged | set(NO_FLAG) == names, sorted(names - flagged - set(NO_FLAG))
    for klass, name in SAMPLES:
        assert name in {f.name for f in dataclasses.fields(klass)}, f"a sample for {klass.__name__}.{name}, gone"


def test_the_identification_keys_are_the_union_of_the_methods_keys():
    keys = {k for cls in CLASSES for k in S.toml_keys(cls)}
    assert set(S.IDENTIFICATION_KEYS) == keys
    # today's TOML names, with a method prefix where the MHE's field shares a name with another
    assert S.toml_keys(S.MHESettings)["mhe_step"] == "step"
    assert S.toml_keys(S.MHESettings)["mhe_solver"] == "solver"
    assert S.toml_keys(S.MHESettings)["mhe_formulation"] == "formulation"
    assert S.toml_keys(S.StaticSettings)["solver"] == "solver"


def test_defaults_are_those_of_the_estimators_before_the_settings_model():
    assert S.settings_for("static") == S.StaticSettings(solver="ipopt", weight_cap=1e6, qpsol="qrqp")
    dp = S.settings_for("dp-usc")
    assert (dp.regularization, dp.modes, dp.static_correction, dp.load_position, dp.coordinates) == (
        "gcv", 0, True, "midpoint", "modal")
    assert dp.lambda_grid == tuple(np.logspace(-6, 2, 25))
    assert (dp.usc_tolerance, dp.usc_max_iterations, dp.usc_acceleration) == (1e-8, 500, "anderson")
    mhe = S.settings_for("mhe")
    assert (mhe.window, mhe.step, mhe.solver, mhe.mhe_regularization, mhe.arrival_cost, mhe.nonnegative,
            mhe.load_cap, mhe.rate_penalty, mhe.formulation_used, mhe.solver_options) == (
        None, None, "direct", "usc", True, False, None, 0.0, "condensed", None)  # osqp before the direct solve


# ---------------------------------------------------------------------------- reachable
@pytest.mark.parametrize("method, cls, name", cases())
def test_every_field_is_reachable_from_the_problem_file(method, cls, name):
    key = {v: k for k, v in S.toml_keys(cls).items()}[name]
    given, held = sample(cls, name)
    problem = problem_with({key: given})
    assert getattr(S.settings_for(method, problem), name) == as_held(held)
    assert getattr(problem.identification, key) == as_held(held)


@pytest.mark.parametrize("method, cls, name", cases())
def test_every_field_is_reachable_from_the_api(method, cls, name, monkeypatch):
    given, held = sample(cls, name)
    assert getattr(S.settings_for(method, REF, **{name: given}), name) == as_held(held)
    seen = capture_estimators(monkeypatch)
    bwim.identify(REF, crossing_record(), method=method, **{name: given})
    assert type(seen["settings"]) is cls and getattr(seen["settings"], name) == as_held(held)
    # the options override the problem file
    other = problem_with({"modes": 3, "regularization": 0.5, "weight_cap": 9e5, "mhe_solver": "ipopt"})
    assert getattr(S.settings_for(method, other, **{name: given}), name) == as_held(held)


@pytest.mark.parametrize("method, cls, name", [c for c in cases() if c[2] in FLAG_OF])
def test_every_field_with_a_flag_is_reachable_from_the_command_line(method, cls, name):
    given, held = sample(cls, name)
    for command in ("identify", "explain"):
        if command == "explain" and name not in EXPLAIN_FLAGS:
            continue
        argv = [command, str(REF_PATH), "--measurements", "m.csv", "--method", method, FLAG_OF[name], str(given)]
        if command == "identify":
            argv += ["--out", "o"]
        options = estimator_options(build_parser().parse_args(argv))
        assert getattr(S.settings_for(method, REF, **options), name) == as_held(held), command


def test_all_fields_at_once_from_each_path():
    for method, cls in S.SETTINGS.items():
        values = {f.name: sample(cls, f.name) for f in dataclasses.fields(cls)}
        expected = cls(**{n: held for n, (_, held) in values.items()})
        toml = {k: values[n][0] for k, n in S.toml_keys(cls).items()}
        assert S.settings_for(method, problem_with(toml)) == expected
        assert S.settings_for(method, REF, **{n: given for n, (given, _) in values.items()}) == expected


def test_a_relative_influence_lines_path_in_the_problem_file_is_taken_from_its_folder(tmp_path):
    problem = problem_with({"influence_lines": "data/influence_lines.csv"})
    il = S.settings_for("static", problem).influence_lines
    assert Path(il) == REF_PATH.parent / "data" / "influence_lines.csv"
    assert S.settings_for("static", problem, influence_lines="x.csv").influence_lines == "x.csv"


def crossing_record():
    """A record that passes bwim.identify's checks of REF (it covers the crossing), all zero."""
    t = np.arange(0.0, REF.time_on_bridge[1] + 0.05, 0.01)
    return bwim.Record(t=t, measured_moments=np.zeros((t.size, len(REF.sensor_positions))),
                       sensor_positions=np.array(REF.sensor_positions))


def capture_estimators(monkeypatch):
    """Replace the three estimators by one that records the settings it was given."""
    from bwim.estimate import Estimate, SolverReport
    from bwim.estimators import dp, mhe, static

    seen = {}

    def fake(problem, record, settings=None, usc=None):
        seen["settings"] = settings
        return Estimate(method="fake", axle_weights=np.zeros(problem.n_axles),
                        solver_report=SolverReport("fake", "fake", True, 0, 0.0), time_s=0.0)

    def fake_dp(problem, record, usc=True, settings=None):
        return fake(problem, record, settings)

    monkeypatch.setattr(static, "identify_static", fake)
    monkeypatch.setattr(dp, "identify_dp", fake_dp)
    monkeypatch.setattr(mhe, "identify_mhe", fake)
    from bwim.estimators.lfm import estimator as lfm

    monkeypatch.setattr(lfm, "identify_lfm", fake)
    return seen


# ---------------------------------------------------------------------------- refused
def misspelled(key: str) -> str:
    """The key with two letters swapped (a typist's slip)."""
    i = max(1, len(key) // 2)
    return key[:i - 1] + key[i] + key[i - 1] + key[i + 1:] if key[i] != key[i - 1] else key + "s"


def assert_one_line_refusal(message: str, key: str, *valid: str):
    assert "\n" not in message
    assert repr(key) in message
    for v in valid:
        assert v in message


@pytest.mark.parametrize("key", S.IDENTIFICATION_KEYS)
def test_a_misspelled_problem_file_key_is_refused_naming_it_and_the_valid_keys(key):
    typo = misspelled(key)
    assert typo not in S.IDENTIFICATION_KEYS
    with pytest.raises(S.SettingKeyError) as err:
        problem_with({typo: 1})
    assert_one_line_refusal(str(err.value), typo, "[identification]", ", ".join(S.IDENTIFICATION_KEYS))
    with pytest.raises(S.SettingKeyError):
        IdentificationSettings({typo: 1})


@pytest.mark.parametrize("method, cls, name", cases())
def test_a_misspelled_option_is_refused_on_every_path_before_anything_runs(method, cls, name, monkeypatch):
    from bwim.estimators.dp import identify_dp
    from bwim.estimators.mhe import identify_mhe
    from bwim.estimators.static import identify_static

    typo = misspelled(name)
    valid = ", ".join(sorted(f.name for f in dataclasses.fields(cls)))
    given = sample(cls, name)[0]
    with pytest.raises(S.SettingKeyError) as err:
        S.settings_for(method, REF, **{typo: given})
    assert_one_line_refusal(str(err.value), typo, f"identify (method {method})", f"options of {method}: {valid}")
    from bwim.estimators.lfm.estimator import identify_lfm

    estimator = {"static": identify_static, "dp": identify_dp, "dp-usc": identify_dp, "mhe": identify_mhe,
                 "lfm": identify_lfm}[method]
    with pytest.raises(S.SettingKeyError, match=repr(typo)):
        estimator(REF, None, **{typo: given})                    # the keyword form of the estimators
    seen = capture_estimators(monkeypatch)
    with pytest.raises(S.SettingKeyError, match=repr(typo)):
        bwim.identify(REF, None, method=method, **{typo: given})
    assert not seen                                              # no estimator was called
    from bwim.studies import study

    with pytest.raises(ValueError, match=rf"methods\[0\]: .*{typo!r}"):
        study._method_specs([{"method": method, typo: given}])


@pytest.mark.parametrize("method", S.METHODS)
def test_a_misspelled_flag_is_refused_by_the_command_line(method, capsys):
    with pytest.raises(SystemExit) as err:
        build_parser().parse_args(["identify", str(REF_PATH), "--measurements", "m.csv", "--out", "o",
                                   "--method", method, "--modez", "3"])
    assert err.value.code == 2 and "--modez" in capsys.readouterr().err


@pytest.mark.parametrize("method, name", [(m, f.name) for m, cls in S.SETTINGS.items()
                                          for other in CLASSES for f in dataclasses.fields(other)
                                          if f.name not in {g.name for g in dataclasses.fields(cls)}])
def test_another_methods_option_is_refused_naming_the_method_and_its_options(method, name):
    cls = S.SETTINGS[method]
    with pytest.raises(S.SettingKeyError) as err:
        S.settings_for(method, REF, **{name: 1})
    assert_one_line_refusal(str(err.value), name, f"identify (method {method})",
                            ", ".join(sorted(f.name for f in dataclasses.fields(cls))))


# ---------------------------------------------------------------------------- the issue's four
def test_the_issues_four_mistakes_each_give_the_one_line_error_naming_the_key(tmp_path, capsys):
    base = ["identify", str(REF_PATH), "--measurements", str(tmp_path / "absent.csv"), "--out", str(tmp_path / "o")]
    for extra, flag in ((["--method", "static", "--modes", "10"], "--modes"),
                        (["--method", "static", "--lambda", "gcv"], "--lambda")):
        assert cli.main(base + extra) == 2                        # refused before the file is read
        err = capsys.readouterr().err.strip()                     # the command line's own name
        assert err == (f"bwim identify: error: {flag} does not apply to --method static (its options: "
                       f"--solver, --influence-lines)")
        assert not (tmp_path / "o").exists()
    with pytest.raises(S.SettingKeyError, match=r"^identify \(method static\): options that do not apply: "
                                                 r"'window'; options of static: "):
        bwim.identify(REF, None, method="static", window=50)
    bad = tmp_path / "typo.toml"
    bad.write_text(REF_PATH.read_text() + "\n[identification]\nusc_tolerence = 1e-3\n")
    with pytest.raises(ValueError, match=r"typo.toml: problem: \[identification\]: keys that apply to no "
                                         r"method: 'usc_tolerence' \(did you mean 'usc_tolerance'\?\); keys of "):
        bwim.load_problem(bad)
    assert cli.main(["identify", str(bad)] + base[2:] + ["--method", "dp-usc"]) == 2
    err = capsys.readouterr().err.strip()
    assert "'usc_tolerence' (did you mean 'usc_tolerance'?)" in err and "\n" not in err


def test_a_bad_value_names_the_key_and_the_value():
    for method, key, value in (("static", "weight_cap", -1.0), ("dp", "usc_tolerance", 0.0),
                               ("mhe", "mhe_step", 0), ("mhe", "mhe_solver", "daqp"),
                               ("dp-usc", "lambda_grid", [1.0, 2.0])):
        with pytest.raises(ValueError, match=rf"identification\.{key}.*{value!r}".replace("[", r"\[")):
            problem_with({key: value})
        name = S.toml_keys(S.SETTINGS[method])[key]
        with pytest.raises(ValueError, match=rf"identification\.{key}"):
            S.settings_for(method, REF, **{name: value})
