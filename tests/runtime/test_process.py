import os
import subprocess
import sys

import pytest

CODE = "from mvs_pipeline.runtime.process import reuse_freed_memory as r; print(r(), r())"


def _run(env_extra: dict) -> str:
    env = {**os.environ, **env_extra}
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the allocator setting is for Linux/glibc")
def test_reuse_freed_memory_applies_once_and_can_be_turned_off():
    assert _run({"MVS_PIPELINE_DEFAULT_MALLOC": ""}) == "True True"
    assert _run({"MVS_PIPELINE_DEFAULT_MALLOC": "1"}) == "False False"
