"""An identified friction model (momobs_jax.logs) deployed: the C runtime compensates the same
torque the library's ``compensate`` adds (its offset's sign is the runtime's), from the model
or its friction.json, through ``momobs export --friction``; a Stribeck term is refused."""

import json

import jax
import numpy as np
import pytest
from test_c_runtime import DT, FO, plant

import momobs_jax as mo
from momobs_jax import logs
from momobs_jax.export import ExportError, c_rollout, load_deployment, observer_friction

MODEL = logs.FrictionModel(
    viscous=np.linspace(0.1, 0.7, 7), coulomb=np.linspace(0.2, 1.0, 7),
    offset=np.linspace(-0.5, 0.4, 7), stribeck=np.zeros(7), v_c=np.linspace(0.02, 0.2, 7),
)  # fmt: skip


def test_the_runtime_compensates_the_identified_torque(tmp_path):
    tau, beta, p, qd, _ = plant(T=800)
    with jax.enable_x64(True):  # the library: the observer fed tau + f(qd)
        known = tau + logs.friction_torque(MODEL, qd)
        ref = np.asarray(mo.observe(FO, mo.ObserverInput(known, beta, p), DT).tau_ext)
    for friction in (MODEL, str(logs.save_friction(MODEL, tmp_path / "friction.json"))):
        dep = load_deployment(FO, dt=DT, friction=friction)
        np.testing.assert_allclose(dep.friction.offset, -MODEL.offset)
        est, _ = c_rollout(dep, tau, beta, p, qd)
        np.testing.assert_allclose(est, ref, rtol=0, atol=1e-9)


def test_export_cli_takes_a_friction_json_and_refuses_a_stribeck_term(tmp_path, capsys):
    from momobs_jax.apps.cli import main

    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({"observer": "FO", "joints": 7, "K": [25.0] * 7}))
    path = logs.save_friction(MODEL, tmp_path / "friction.json")
    out = tmp_path / "deploy.json"
    assert main(["export", str(gains), "--to", "json", "--dt", "0.001", "--friction", str(path),
                 "--out", str(out)]) == 0  # fmt: skip
    doc = json.loads(out.read_text())
    np.testing.assert_allclose(doc["friction"]["offset"], -MODEL.offset)
    np.testing.assert_allclose(doc["friction"]["v_c"], MODEL.v_c)
    bumpy = MODEL._replace(stribeck=np.full(7, 0.3))
    with pytest.raises(ExportError, match="Stribeck term"):
        observer_friction(bumpy)
    logs.save_friction(bumpy, tmp_path / "bumpy.json")
    assert main(["export", str(gains), "--to", "json", "--dt", "0.001", "--friction",
                 str(tmp_path / "bumpy.json")]) == 2  # fmt: skip
    assert "Stribeck term" in capsys.readouterr().err
    assert main(["export", str(gains), "--to", "json", "--dt", "0.001", "--friction",
                 str(tmp_path / "missing.json")]) == 2  # fmt: skip
    assert "friction: no friction model at" in capsys.readouterr().err
