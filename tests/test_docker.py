"""`docker-compose up` of grid B, on images built here from a local Debian base (no registry)."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

from orchestrator.compose import compose_yaml
from orchestrator.config import ExperimentConfig, ProtocolConfig
from orchestrator.experiment import cost_sha256
from tests.test_distributed import ROOT, engine_run


def _docker_ok() -> str | None:
    if shutil.which("docker") is None or shutil.which("docker-compose") is None:
        return "docker or docker-compose is not installed"
    if os.geteuid() != 0:
        return "needs root (docker socket, debootstrap)"
    if subprocess.run(["docker", "info"], capture_output=True, timeout=60).returncode != 0:
        return "the docker engine does not answer"
    return None


@pytest.mark.timeout(900)
def test_docker_compose_up_learns_grid_b_like_the_engine(tmp_path):
    why = _docker_ok()
    if why:
        pytest.skip(why)
    build = subprocess.run(["bash", str(ROOT / "deploy" / "build-images.sh")], capture_output=True, text=True,
                           timeout=800, cwd=ROOT, env={**os.environ, "PY": str(ROOT / ".venv" / "bin" / "python")})
    if build.returncode != 0:
        base = subprocess.run(["docker", "image", "inspect", "dvf-base:local"], capture_output=True)
        if base.returncode != 0:  # the Debian mirror, not our code: say so and skip
            pytest.skip(f"could not build the Debian base image: {build.stderr.strip().splitlines()[-1:]}")
        pytest.fail(f"building dvf:latest failed: {build.stderr[-2000:]}")
    compose = tmp_path / "docker-compose.yml"
    compose.write_text(compose_yaml("B", "dvf", 900, 300))
    project = f"dvftest{os.getpid()}"
    dc = ["docker-compose", "-f", str(compose), "-p", project]
    try:
        up = subprocess.run([*dc, "up", "--no-build", "--abort-on-container-exit", "--exit-code-from", "orchestrator"],
                            capture_output=True, text=True, timeout=400)
        assert up.returncode == 0, up.stdout[-3000:]
        out = subprocess.run(["docker", "run", "--rm", "-v", f"{project}_runs:/runs", "dvf:latest", "python", "-c",
                              "import json; print(json.load(open('/runs/B/summary.json'))['runs'][0]"
                              "['cost_series_sha256'])"], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        cost, _ = engine_run("B", "dvf", ExperimentConfig(protocol=ProtocolConfig(learn_steps=900, eval_steps=300)))
        assert out.stdout.strip() == cost_sha256(cost)
    finally:
        subprocess.run([*dc, "down", "-v", "--remove-orphans"], capture_output=True, timeout=120)
