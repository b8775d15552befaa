"""The model Functions export to C: generate, compile with gcc, load with `ca.external`, compare to Python."""

from __future__ import annotations

import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest

from hopopt.models import so3
from hopopt.models.srb import SRBModel

SRB_FUNCTIONS = (
    "srb_wrench",
    "srb_dynamics",
    "srb_dynamics_disturbed",
    "srb_step",
    "srb_step_packed",
    "srb_linearization",
    "srb_step_linearization",
)


@pytest.fixture(scope="module")
def plant(params):
    # The drag variant: the same expressions plus the drag term, so it covers both.
    return SRBModel(params, propeller_drag=True)


@pytest.fixture(scope="module")
def library(tmp_path_factory, plant, leg):
    """One C file with every exported Function, compiled into a shared object."""
    compiler = shutil.which("gcc")
    if compiler is None:
        raise RuntimeError("gcc is required to test the C export")
    folder = tmp_path_factory.mktemp("codegen")
    generator = ca.CodeGenerator("hopopt_models.c", {"with_header": True})
    generator.add(leg.functions["leg_jacobian"])
    for name in SRB_FUNCTIONS:
        generator.add(plant.functions[name])
    generator.generate(str(folder) + "/")
    source, shared = folder / "hopopt_models.c", folder / "libhopopt_models.so"
    result = subprocess.run(
        [compiler, "-shared", "-fPIC", "-O2", "-o", str(shared), str(source), "-lm"], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    return shared


def assert_same(compiled: ca.Function, reference: ca.Function, args):
    out_c, out_py = compiled(*args), reference(*args)
    if not isinstance(out_c, (list, tuple)):
        out_c, out_py = [out_c], [out_py]
    for name, a, b in zip(reference.name_out(), out_c, out_py):
        a, b = np.asarray(a), np.asarray(b)
        assert np.isfinite(b).all()
        scale = max(np.abs(b).max(), 1e-300)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * scale, err_msg=name)


def test_leg_jacobian_exports(library, leg, params):
    compiled = ca.external("leg_jacobian", str(library))
    rng = np.random.default_rng(0)
    for _ in range(20):
        p_foot = np.array([*rng.uniform(-0.1, 0.1, 2), -params.robot.l0 + rng.uniform(-0.05, 0.03)])
        q = leg.ik(p_foot)
        J = np.asarray(compiled(q))
        assert np.abs(J).max() > 1e-3  # a real Jacobian, not zeros
        assert_same(compiled, leg.functions["leg_jacobian"], [q])


@pytest.mark.parametrize("name", SRB_FUNCTIONS)
def test_srb_functions_export(library, plant, name):
    reference = plant.functions[name]
    compiled = ca.external(name, str(library))
    assert compiled.name_in() == reference.name_in() and compiled.name_out() == reference.name_out()
    rng = np.random.default_rng(1)
    for _ in range(10):
        values = {
            "p": rng.normal(size=3),
            "v": rng.normal(size=3),
            "R": so3.exp_np(rng.normal(size=3)),
            "omega": 3.0 * rng.normal(size=3),
            "f_c": np.array([*rng.normal(scale=20.0, size=2), rng.uniform(0.0, 200.0)]),
            "t": rng.uniform(0.0, 10.0, 3),
            "r_c": np.array([*rng.normal(scale=0.1, size=2), -0.45]),
            "F_ext": rng.normal(size=3),
            "tau_ext": rng.normal(size=3),
            "dt": rng.uniform(1e-3, 2e-2),
        }
        values["x"] = np.concatenate([values["p"], values["v"], values["R"].ravel(), values["omega"]])
        values["u"] = np.concatenate([values[k] for k in ("f_c", "t", "r_c", "F_ext", "tau_ext")])
        assert_same(compiled, reference, [values[arg] for arg in reference.name_in()])
