"""docker/compose.yaml: the studio topology, read as YAML here, and checked by
`docker compose config` (or docker-compose) where one is installed (no daemon needed)."""
import os
import pathlib
import shutil
import subprocess

import pytest
import yaml

COMPOSE = pathlib.Path(__file__).resolve().parents[1] / "docker" / "compose.yaml"
ENV = {**os.environ, "REDIS_PASSWORD": "test-password", "STBN_TOKENS": "test-token"}


def _compose_command():
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


def test_compose_file_has_the_studio_topology():
    services = yaml.safe_load(COMPOSE.read_text())["services"]
    assert set(services) == {"redis", "api", "worker"}
    redis, api, worker = services["redis"], services["api"], services["worker"]
    assert "--appendonly yes" in " ".join(redis["command"]) and "redis-data:/data" in redis["volumes"]
    assert "healthcheck" in api and "/healthz" in " ".join(api["healthcheck"]["test"])
    assert api["image"] == worker["image"]                     # one image for both
    assert api["build"] == worker["build"]                     # built by either (older compose)
    assert "cache:/cache" in api["volumes"] and "cache:/cache" in worker["volumes"]
    # --scale worker=N: no fixed name or published port
    assert "container_name" not in worker and "ports" not in worker


@pytest.mark.slow
@pytest.mark.skipif(_compose_command() is None, reason="neither `docker compose` nor docker-compose is installed")
def test_docker_compose_config_accepts_the_file():
    cmd = _compose_command() + ["-f", str(COMPOSE)]
    ok = subprocess.run(cmd + ["config", "-q"], env=ENV, capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    resolved = subprocess.run(cmd + ["config"], env=ENV, capture_output=True, text=True, timeout=60).stdout
    assert "redis://:test-password@redis:6379/0" in resolved
    unset = {k: v for k, v in ENV.items() if k != "STBN_TOKENS"}
    refused = subprocess.run(cmd + ["config", "-q"], env=unset, capture_output=True, text=True, timeout=60)
    assert refused.returncode != 0 and "STBN_TOKENS" in refused.stderr   # never open by accident
