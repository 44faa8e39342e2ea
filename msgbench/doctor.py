"""``msgbench doctor``: check that this machine can run msgbench, and say how to fix it.

Each simulator or Ray check runs in its own subprocess: a broken Vulkan driver can
abort a process, and SAPIEN picks its device once per process.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

KEY_PACKAGES = (
    "torch", "numpy", "mani-skill", "sapien", "ray", "rerun-sdk", "viser",
    "pandas", "pyarrow", "pydantic", "typer", "rich", "matplotlib", "roma",
)  # fmt: skip

APT_FIX = (
    "bash scripts/setup.sh  (or by hand on Debian 12: add bookworm-backports to apt's sources, then "
    "apt-get update && apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1; "
    "on Debian 13: apt-get install mesa-vulkan-drivers libvulkan1)"
)


@dataclasses.dataclass
class CheckResult:
    name: str
    ok: bool
    detail: str
    fix: str = ""


_VULKAN_PROBE = """
import json, sapien
print(json.dumps(sapien.render.get_device_summary()))
"""

_ENV_PROBE = """
import json, time
t = time.perf_counter()
import gymnasium as gym
import mani_skill.envs  # registers the envs
env = gym.make("PickCube-v1", obs_mode="state", control_mode="pd_ee_pose", robot_uids="panda",
               sim_backend="physx_cpu", render_mode="rgb_array",
               human_render_camera_configs=dict(width=128, height=128))
env.reset(seed=0)
_, _, _, _, info = env.step(env.action_space.sample())
img = env.render()
shape = list(img.shape)
env.close()
print(json.dumps({"shape": shape, "dtype": str(img.dtype), "has_success": "success" in info,
                  "seconds": time.perf_counter() - t}))
"""

_RAY_PROBE = """
import json, os, time
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
t = time.perf_counter()
import ray
ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False, configure_logging=False)
@ray.remote
def add(a, b):
    return a + b
value = ray.get(add.remote(1, 2))
ray.shutdown()
print(json.dumps({"value": value, "seconds": time.perf_counter() - t}))
"""


def _probe(code: str, timeout: float) -> tuple[dict | None, str]:
    """Run code in a fresh interpreter; return (last JSON line, error text)."""
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", PYTHONWARNINGS="ignore")
    try:
        proc = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env
        )
    except subprocess.TimeoutExpired:
        return None, f"timed out after {timeout:.0f} s"
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    if proc.returncode == 0 and lines:
        try:
            return json.loads(lines[-1]), ""
        except json.JSONDecodeError:
            pass
    err = (proc.stderr.strip().splitlines() or [f"exit code {proc.returncode}"])[-1]
    return None, err


def _icd_problem() -> str:
    """A reason the Vulkan loader will find no driver, judged from the environment, or ''."""
    for var in ("VK_ICD_FILENAMES", "VK_DRIVER_FILES"):
        value = os.environ.get(var)
        if value:
            missing = [p for p in value.split(os.pathsep) if p and not Path(p).is_file()]
            if missing:
                return f"{var} points at a missing file: {', '.join(missing)}"
    return ""


def _vulkan_fix() -> str:
    problem = _icd_problem()
    if problem:
        return f"{problem}. Unset it, or point it at /usr/share/vulkan/icd.d/lvp_icd.json"
    return APT_FIX


def check_vulkan() -> CheckResult:
    out, err = _probe(_VULKAN_PROBE, timeout=60)
    if out is None:
        return CheckResult("Vulkan device (SAPIEN)", False, err or "no device", _vulkan_fix())
    summary = str(out)
    supported = "Supported: 1" in summary
    first = summary.strip().splitlines()[0] if summary.strip() else "no device listed"
    if not supported:
        return CheckResult(
            "Vulkan device (SAPIEN)", False, f"{first} (not supported by SAPIEN)", _vulkan_fix()
        )
    return CheckResult("Vulkan device (SAPIEN)", True, first)


def check_maniskill() -> CheckResult:
    name = "ManiSkill PickCube-v1 (make, reset, step, 128x128 RGB)"
    out, err = _probe(_ENV_PROBE, timeout=180)
    if out is None:
        fix = _vulkan_fix() if "render" in err.lower() or "vulkan" in err.lower() else (
            "bash scripts/setup.sh, then run msgbench doctor again"
        )
        return CheckResult(name, False, err, fix)
    shape = out["shape"]
    ok = shape[-3:] == [128, 128, 3] and out["dtype"].endswith("uint8") and out["has_success"]
    detail = f"frame {shape} {out['dtype']}, {out['seconds']:.1f} s"
    return CheckResult(name, ok, detail, "" if ok else "reinstall: bash scripts/setup.sh")


def check_ray() -> CheckResult:
    name = "Ray (local, offline, no dashboard)"
    out, err = _probe(_RAY_PROBE, timeout=180)
    if out is None or out.get("value") != 3:
        return CheckResult(
            name, False, err or f"unexpected result {out}",
            "ray stop --force (a stale cluster), check /tmp has free space, then bash scripts/setup.sh",
        )
    return CheckResult(name, True, f"started, ran a task and stopped in {out['seconds']:.1f} s")


def check_versions() -> CheckResult:
    found, missing = [], []
    for pkg in KEY_PACKAGES:
        try:
            found.append(f"{pkg} {importlib.metadata.version(pkg)}")
        except importlib.metadata.PackageNotFoundError:
            missing.append(pkg)
    if missing:
        return CheckResult(
            "Package versions", False, "missing: " + ", ".join(missing), "bash scripts/setup.sh"
        )
    return CheckResult("Package versions", True, "; ".join(found))


def run_checks() -> list[CheckResult]:
    """Run every check; the subprocess probes run side by side."""
    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = [pool.submit(f) for f in (check_vulkan, check_maniskill, check_ray)]
        results = [f.result() for f in futures]
    results.append(check_versions())
    return results
