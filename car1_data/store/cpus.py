"""How many CPUs this process may use: its scheduler affinity, capped by its cgroup's CPU
quota (a container or a Slurm/Kubernetes job is often given fewer cores than the machine
has, and ``os.cpu_count()`` counts the machine's)."""
from __future__ import annotations

import math
import os
from pathlib import Path


def usable_cpus(proc_cgroup: str | Path = "/proc/self/cgroup", cgroup_root: str | Path = "/sys/fs/cgroup") -> int:
    """min(affinity, ceil(cgroup quota / period)), at least 1. The quota of the process's
    cgroup and of every cgroup above it counts (the tightest one wins); cgroup v2's
    ``cpu.max`` and v1's ``cpu.cfs_quota_us`` / ``cpu.cfs_period_us`` are both read."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cpus = os.cpu_count() or 1
    quota = cgroup_cpu_quota(proc_cgroup, cgroup_root)
    if quota is not None:
        cpus = min(cpus, max(1, math.ceil(quota)))
    return max(1, cpus)


def cgroup_cpu_quota(proc_cgroup: str | Path = "/proc/self/cgroup", cgroup_root: str | Path = "/sys/fs/cgroup") -> float | None:
    """The tightest CPU quota (in CPUs, e.g. 2.5) over this process's cgroup and its
    ancestors, or None when there is none (or no cgroup filesystem)."""
    try:
        lines = Path(proc_cgroup).read_text().splitlines()
    except OSError:
        return None
    root = Path(cgroup_root)
    quotas = []
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, path = parts
        if controllers == "":  # cgroup v2: "0::/path"
            for folder in _folders_up(root, path):
                quotas.append(_v2_quota(folder / "cpu.max"))
        elif "cpu" in controllers.split(","):  # cgroup v1: "4:cpu,cpuacct:/path"
            for mount in (root / controllers, root / "cpu", root / "cpu,cpuacct"):
                if mount.is_dir():
                    for folder in _folders_up(mount, path):
                        quotas.append(_v1_quota(folder))
                    break
    quotas = [q for q in quotas if q is not None]
    return min(quotas) if quotas else None


def _folders_up(mount: Path, path: str) -> list[Path]:
    """``mount/path`` and each folder above it up to ``mount`` (inside a container the
    process's cgroup path may not exist under the mount: then only the mount itself)."""
    parts = [p for p in path.strip("/").split("/") if p]
    folders = [mount.joinpath(*parts[:k]) for k in range(len(parts), -1, -1)]
    return [f for f in folders if f.is_dir()]


def _v2_quota(path: Path) -> float | None:
    try:
        quota, period = path.read_text().split()[:2]
    except (OSError, ValueError):
        return None
    if quota == "max":
        return None
    return int(quota) / int(period)


def _v1_quota(folder: Path) -> float | None:
    try:
        quota = int((folder / "cpu.cfs_quota_us").read_text())
        period = int((folder / "cpu.cfs_period_us").read_text())
    except (OSError, ValueError):
        return None
    if quota <= 0 or period <= 0:  # -1: no quota
        return None
    return quota / period
