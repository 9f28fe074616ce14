"""Without an optional extra, the commands that need it say which one, in one line.

Each test hides one package of an extra (None in sys.modules makes its import fail as if it were
not installed) and drops the fidex modules that imported it, so that they are imported again.
"""

import argparse
import sys

import pytest

from fidex.service.actuator import BackendError, open_device
from fidex.service.sim_loading import SimUnavailable, load_sim


def hide(monkeypatch, package: str, *importers: str) -> None:
    monkeypatch.setitem(sys.modules, package, None)
    for name in list(sys.modules):
        if any(name == m or name.startswith(m + ".") for m in importers):
            monkeypatch.delitem(sys.modules, name)


def test_the_simulated_world_names_the_sim_extra(monkeypatch):
    hide(monkeypatch, "mujoco", "fidex.service.sim")
    with pytest.raises(SimUnavailable, match=r"needs mujoco, which is not installed: pip install 'fidex\[sim\]'") \
            as raised:
        load_sim()
    assert "\n" not in str(raised.value)


def test_the_feetech_backend_names_the_feetech_extra(monkeypatch, so100, tmp_path):
    hide(monkeypatch, "scservo_sdk", "fidex.service.actuator.feetech")
    with pytest.raises(BackendError, match=r"needs scservo_sdk, which is not installed: pip install 'fidex\[feetech\]'"):
        open_device("feetech", so100, port="/dev/null", calibration=tmp_path / "arm.json")


def test_fidex_bench_names_the_bench_extra(monkeypatch, capsys, tmp_path):
    from fidex.tools import bench_command

    hide(monkeypatch, "mink", "fidex.tools.bench")
    code = bench_command.run(argparse.Namespace(quick=True, out=tmp_path, seed=0))
    assert code == 2
    assert capsys.readouterr().err == "fidex bench: needs mink, which is not installed: pip install 'fidex[bench]'\n"
    assert not any(tmp_path.iterdir())


def test_the_rerun_view_names_the_viz_extra(monkeypatch, so100, tmp_path):
    from fidex.service.rerun_view import RerunUnavailable, RerunView

    hide(monkeypatch, "rerun")
    with pytest.raises(RerunUnavailable, match=r"needs rerun-sdk, which is not installed: pip install 'fidex\[viz\]'"):
        RerunView(so100, str(tmp_path / "run.rrd"))
