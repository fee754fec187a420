"""DESIGN §8.13: a backend that drives real hardware runs only when the run config says
``hardware_armed: true`` *and* the operator confirms at run time (``--arm-hardware``); the
simulator is the default. No dVRK backend exists yet, so the hardware here is the test kit's
fake devices with the backend's ``hardware`` flag set: the rule lives in ``Session.create``,
whatever the backend."""

from __future__ import annotations

from pathlib import Path

import pytest

import executive.session as session_module
from executive.cli import EXIT_INVALID, EXIT_OK, main
from executive.config import RunConfig, load_run_config
from executive.session import ArmingError, Session
from executive.testing.backend import FakeBackend, FakeBackendOptions

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "trees" / "demo.yaml"
DEMO_CONFIG = ROOT / "config" / "demo.yaml"


class HardwareFake(FakeBackend):
    """The fake devices, declared real."""

    hardware = True

    def __init__(self) -> None:
        super().__init__(FakeBackendOptions(), seed=0)
        self.closed = False

    def close(self) -> None:
        self.closed = True
        super().close()


def demo_config(*, armed: bool) -> RunConfig:
    config = load_run_config(DEMO_CONFIG)
    return RunConfig.model_validate({**config.model_dump(), "hardware_armed": armed})


def untouched(backend: HardwareFake) -> bool:
    """Nothing was commanded: no arm received a goal, energy was never switched on."""
    return (all(not arm.servo_goals for arm in backend.arms.values())
            and not backend.energy_unit.edges)


@pytest.mark.parametrize(("armed", "confirmed"), [(False, False), (True, False), (False, True)])
def test_hardware_is_refused_unless_armed_in_the_config_and_confirmed_at_run_time(
        tmp_path: Path, armed: bool, confirmed: bool) -> None:
    backend = HardwareFake()
    out = tmp_path / "run"
    with pytest.raises(ArmingError, match=r"set hardware_armed: true .* \(--arm-hardware\)"):
        Session.create(DEMO, demo_config(armed=armed), out=out, backend=backend,
                       confirm_hardware=confirmed)
    assert backend.closed  # the devices are let go of, not left connected
    assert untouched(backend)
    assert not out.exists()  # refused before the run's folder or audit log exists


def test_armed_and_confirmed_hardware_runs(tmp_path: Path) -> None:
    backend = HardwareFake()
    session = Session.create(DEMO, demo_config(armed=True), out=tmp_path / "run",
                             backend=backend, confirm_hardware=True)
    try:
        assert session.backend is backend
        assert not backend.closed
    finally:
        session._close()
    assert (tmp_path / "run" / "events.jsonl").exists()


def test_the_simulator_and_the_fakes_need_no_arming(tmp_path: Path) -> None:
    session = Session.create(DEMO, demo_config(armed=False), out=tmp_path / "run")
    session._close()
    assert not session.backend.hardware


def test_the_cli_refuses_unarmed_hardware_with_a_clear_message_and_runs_it_armed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    backends: list[HardwareFake] = []

    def hardware_backend(*_args: object) -> HardwareFake:
        backends.append(HardwareFake())
        return backends[-1]

    monkeypatch.setattr(session_module, "create_backend", hardware_backend)
    code = main(["run", str(DEMO), "--config", str(DEMO_CONFIG), "--autonomy", "full",
                 "--out", str(tmp_path / "refused")])
    assert code == EXIT_INVALID
    assert "drives real hardware: set hardware_armed: true" in capsys.readouterr().err
    assert untouched(backends[-1])

    armed = tmp_path / "armed.yaml"
    armed.write_text(DEMO_CONFIG.read_text() + "hardware_armed: true\n")
    code = main(["run", str(DEMO), "--config", str(armed), "--autonomy", "full",
                 "--arm-hardware", "--out", str(tmp_path / "armed")])
    assert code == EXIT_OK, capsys.readouterr()
    assert backends[-1].energy_unit.edges  # the demo ran on it, energy and all
