"""Server slots (clear/envs/carla/server_slots.py): each env of a host claims a CARLA server no other live
env of that host holds, across processes, and a dead process's claims are free again."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from clear.config import ConfigError
from clear.envs.carla.config import CarlaBackendConfig
from clear.envs.carla.server_slots import claim_server_slot


def backend(tmp_path, servers: int = 3) -> CarlaBackendConfig:
    return CarlaBackendConfig(servers_per_host=servers, slot_lock_dir=str(tmp_path / "slots"))


def test_claims_prefer_their_slot_and_skip_taken_ones(tmp_path):
    config = backend(tmp_path)
    slots = [claim_server_slot(config, preferred) for preferred in (1, 1, 1)]
    assert [s.index for s in slots] == [1, 2, 0]
    assert [s.connection.port for s in slots] == [2004, 2008, 2000]
    assert all(s.held for s in slots)
    with pytest.raises(ConfigError, match="'servers_per_host': all 3 CARLA server slots of host .* are taken"):
        claim_server_slot(config, 0)
    slots[2].release()
    slots[2].release()  # twice is harmless
    assert not slots[2].held and claim_server_slot(config, 2).index == 0  # the freed one, not the preferred


def claim_in_subprocess(config: CarlaBackendConfig, then: str) -> subprocess.Popen:
    code = textwrap.dedent(
        f"""
        import os, sys, time
        from clear.envs.carla.config import CarlaBackendConfig
        from clear.envs.carla.server_slots import claim_server_slot
        slot = claim_server_slot(CarlaBackendConfig(servers_per_host=2, slot_lock_dir={config.slot_lock_dir!r}), 0)
        print(slot.index, flush=True)
        {then}
        """
    )
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True)


def test_a_live_process_holds_its_slot_and_a_killed_one_frees_it(tmp_path):
    config = backend(tmp_path, servers=2)
    holder = claim_in_subprocess(config, "sys.stdin.read()")  # holds slot 0 until stdin closes
    try:
        assert holder.stdout.readline().strip() == "0"
        mine = claim_server_slot(config, 0)
        assert mine.index == 1  # slot 0 is the other process's
        holder.kill()  # a crashed simulator actor: no release() ran
        holder.wait(timeout=30)
        assert claim_server_slot(config, 0).index == 0  # the kernel dropped its lock
    finally:
        holder.kill()
        holder.wait(timeout=30)


def test_an_unusable_lock_folder_is_named(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    config = CarlaBackendConfig(servers_per_host=1, slot_lock_dir=str(blocker / "slots"))
    with pytest.raises(ConfigError, match="'slot_lock_dir': cannot create"):
        claim_server_slot(config, 0)
    with pytest.raises(ConfigError, match="'slot_lock_dir': must be an absolute path, got 'slots'"):
        CarlaBackendConfig(slot_lock_dir="slots").validate()
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "127.0.0.1-2000.lock").mkdir()  # not a file: cannot be opened as a lock
    with pytest.raises(ConfigError, match="'slot_lock_dir': cannot open"):
        claim_server_slot(CarlaBackendConfig(servers_per_host=1, slot_lock_dir=str(taken)), 0)


def test_an_env_refused_after_its_routes_load_holds_no_server(tmp_path):
    import fake_carla  # tests/fake_carla.py
    from test_carla_env import carla_config

    from clear.envs.carla.env import CarlaDriveEnv

    slots = {"servers_per_host": 1, "slot_lock_dir": str(tmp_path / "slots")}
    bad = carla_config(tmp_path, carla={**slots, "connection": {"fixed_delta_seconds": 0.03}})  # 0.2 s / 0.03
    with pytest.raises(ConfigError, match="fixed_delta_seconds"):
        CarlaDriveEnv(bad, 0, carla_module=fake_carla.module())
    env = CarlaDriveEnv(carla_config(tmp_path, carla=slots), 0, carla_module=fake_carla.module())  # the one server
    assert env.server_slot is not None and env.server_slot.held
    env.close()
