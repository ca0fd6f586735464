"""Slurm job states where `sacct` does not work (a cluster without accounting, like a single node).

submitit reads job states with `sacct`; with `AccountingStorageType=accounting_storage/none` that
call fails on every poll (and logs a warning each time), so a job that ends without a result
(`scancel`, a node failure) is never seen to end. `squeue --states=all` shows a finished job for
`MinJobAge` seconds (default 300): read the states from there, and treat a job that was seen and has
left the queue without a result as ended ('GONE': the dispatcher's worker loss).
"""
from __future__ import annotations

import shutil
import subprocess

GONE = "GONE"  # not a Slurm state: left squeue's list (older than MinJobAge) without a result


def accounting_off() -> bool:
    """True when this cluster's controller keeps no accounting (sacct cannot answer)."""
    if shutil.which("scontrol") is None:
        return False
    try:
        out = subprocess.run(["scontrol", "show", "config"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return False
    for line in out.splitlines():
        key, _, value = line.partition("=")
        if key.strip() == "AccountingStorageType":
            return value.strip() in ("accounting_storage/none", "(null)", "")
    return False


ACTIVE = {"PENDING", "RUNNING", "CONFIGURING", "COMPLETING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED",
          "RESIZING", "SUSPENDED", "STOPPED", "SIGNALING", "STAGE_OUT"}


def queued(active_only: bool = False) -> set[str]:
    """This user's job ids in squeue (an array's pending elements expanded: 12_3), optionally only
    those not yet ended."""
    from submitit.slurm.slurm import read_job_id

    try:
        out = subprocess.run(["squeue", "--noheader", "--states=all", "--me", "--format=%i|%T"],
                             capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return set()
    ids = set()
    for line in out.split():
        job_id, _, state = line.partition("|")
        if active_only and state not in ACTIVE:
            continue
        for parts in read_job_id(job_id):
            if len(parts) == 1:
                ids.add(parts[0])
            else:
                ids |= {f"{parts[0]}_{i}" for i in range(int(parts[1]), int(parts[-1]) + 1)}
    return ids


def queue_watcher(delay_s: float = 60.0):
    """A submitit InfoWatcher fed by squeue (one call for all of this user's jobs)."""
    from submitit.slurm.slurm import SlurmInfoWatcher

    class QueueWatcher(SlurmInfoWatcher):
        def _make_command(self):
            if not self._registered - self._finished:
                return None
            return ["squeue", "--noheader", "--states=all", "--format=%i|%T|%N", "--me"]

        def read_info(self, string):
            text = string.decode() if isinstance(string, bytes) else string
            info = super().read_info("JobID|State|NodeList\n" + text)
            for job_id in self._registered - self._finished:  # seen before, now gone from the queue
                if job_id not in info and job_id in self._info_dict:
                    info[job_id] = {"JobID": job_id, "State": GONE, "NodeList": ""}
            return info

    return QueueWatcher(delay_s=int(delay_s))
