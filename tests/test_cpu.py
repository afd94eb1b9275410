"""OpenMP's wait policy chosen from the load as a command starts (meshreg.cpu)."""
import os
import subprocess
import sys

import pytest

from meshreg import cpu

CHECK = "import os, sys; from meshreg import cpu; p = cpu.share_if_busy(); print(p, os.environ.get('OMP_WAIT_POLICY'), 'torch' in sys.modules)"


def _policy(**env_extra):
    """(policy returned, OMP_WAIT_POLICY after) in a fresh process."""
    env = {**{k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}, **env_extra}
    out = subprocess.run([sys.executable, "-c", CHECK], env=env, capture_output=True, text=True, check=True).stdout.split()
    assert out[2] == "False"  # the check itself imports no torch
    return out[0], out[1]


def test_wait_policy_decision():
    assert cpu.wait_policy(0, 2, 2) == "active"
    assert cpu.wait_policy(1, 2, 2) == "passive"
    assert cpu.wait_policy(1, 4, 8) == "active"  # room to spare
    assert cpu.wait_policy(5, 4, 8) == "passive"


@pytest.mark.skipif(not os.path.exists("/proc/loadavg"), reason="reads Linux's /proc/loadavg")
def test_busy_cpu_makes_the_policy_passive():
    """Busy loops on every core: a command starting now sleeps its waiting threads."""
    spin = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(cpu.cores())]
    try:
        import time

        time.sleep(0.5)
        assert cpu.busy_elsewhere() >= 1
        assert _policy() == ("passive", "PASSIVE")
    finally:
        for p in spin:
            p.kill()
            p.wait()


def test_the_users_policy_and_an_imported_torch_are_left_alone(monkeypatch):
    assert _policy(OMP_WAIT_POLICY="ACTIVE") == ("active", "ACTIVE")
    import torch  # noqa: F401  (in this process: too late to choose)

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    monkeypatch.setattr(cpu, "busy_elsewhere", lambda: 64)
    assert cpu.share_if_busy() == "active"
    assert "OMP_WAIT_POLICY" not in os.environ
