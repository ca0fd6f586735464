"""Run-directory layout and its manifest: what exists, with which checksum, at which stage.

The manifest is the single source of truth for resuming: a shard counts as done only when its
file exists AND its sha256 matches the manifest entry. Several worker processes may record
shards at once, so every update is a read-modify-write under an exclusive flock on
RUN_DIR/.manifest.lock, and the JSON itself is replaced atomically (readers need no lock).
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterator

from .atomic import atomic_path, atomic_write_bytes, sha256_file
from .errors import CorruptShardError, RunDirError, RunLockedError

MANIFEST = "manifest.json"
MANIFEST_PREV = "manifest.json.prev"  # the version before the last update (RunDir.repair restores it)
CONFIG_YAML = "config.yaml"
LOCK = ".manifest.lock"
RUN_LOCK = ".run.lock"  # held for a whole command that writes into the run (RunDir.exclusive)
_TEMP_RE = re.compile(r"^\..+\.tmp$")
_ITER_RE = re.compile(r"^iter_\d{3,}$")
_SHARD_RE = re.compile(r"^shard_(\d{5,})\.parquet$")
SHARD_KINDS = ("tasks", "trajectories", "targets")
JOB_LOGS = "slurm_logs"  # a plain sbatch array's --output / --error folder  # storage.atomic's temporaries: .<name>.<random>.tmp
MANIFEST_VERSION = 2  # 2: the manifest carries its own checksum and config.yaml's
DONE = "done"
CHECKSUM_KEY = "checksum"
# What a run directory holds besides its manifest: a folder with any of these and no manifest is a
# run whose manifest was lost, never a place to start a new run.
RUN_FILES = (CONFIG_YAML, MANIFEST_PREV, "iter_*", "evaluation")


class StoredConfig(dict):
    """A run's config snapshot as RunDir.config() returns it: marks it as read from a run directory,
    which someone else may have written (gtl_pipeline.config takes no shell-bearing options from it)."""

    from_run_dir = True


def manifest_checksum(manifest: dict[str, Any]) -> str:
    """sha256 of the manifest's canonical JSON without its own checksum field."""
    import hashlib

    body = {k: v for k, v in manifest.items() if k != CHECKSUM_KEY}
    return hashlib.sha256(json.dumps(body, indent=1, sort_keys=True).encode()).hexdigest()


def config_digest(config: dict[str, Any]) -> str:
    """sha256 of a config dict's canonical JSON (what an output's entry records it was made with)."""
    import hashlib

    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


def _inside(rel: str) -> bool:
    """A manifest key names a file inside the run: relative, no '..', no empty part."""
    parts = rel.split("/")
    return bool(rel) and not rel.startswith("/") and "\\" not in rel and all(p not in ("", ".", "..") for p in parts)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()) + f".{int(time.time() * 1000) % 1000:03d}Z"


def _jsonable(obj: Any, what: str) -> Any:
    """Round-trip through JSON so comparisons see what will be stored (tuples -> lists...)."""
    try:
        return json.loads(json.dumps(obj))
    except (TypeError, ValueError) as exc:
        raise RunDirError(f"{what} is not JSON-serialisable: {exc}") from exc


# Run locks this process holds: (pid, lock path) -> [open lock file, depth]. flock belongs to an open
# file, so a nested exclusive() in the same process must reuse the first one instead of opening again.
_HELD: dict[tuple[int, str], list] = {}
_HELD_GUARD = threading.Lock()


def _open_by_live_process(paths: set[str]) -> set[str]:
    """Which of `paths` some live process has open (Linux /proc; elsewhere: none known)."""
    found: set[str] = set()
    proc = Path("/proc")
    if not paths or not proc.is_dir():
        return found
    for pid_dir in proc.iterdir():
        if not pid_dir.name.isdigit():
            continue
        try:
            for fd in (pid_dir / "fd").iterdir():
                with contextlib.suppress(OSError):
                    target = os.readlink(fd)
                    if target in paths:
                        found.add(target)
        except OSError:  # the process ended, or its fds are not ours to see
            continue
    return found


def _lock_holder(lock) -> str:
    """Who holds the run lock, from what the holder wrote into the lock file."""
    for _ in range(5):  # the holder writes its pid just after taking the lock
        lock.seek(0)
        text = lock.read().strip()
        if text:
            break
        time.sleep(0.05)
    try:
        info = json.loads(text)
        return (f"pid {int(info['pid'])} on {info.get('host', '?')} ({info.get('command', '?')}, "
                f"since {info.get('since', '?')})")
    except (ValueError, KeyError, TypeError):
        return "another process (pid not recorded)"


class RunDir:
    """Paths of one run and its manifest.json (config snapshot, iteration states, shards)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).absolute()  # paths it hands out must not depend on a later chdir
        self.removed_temporaries: list[Path] = []  # what exclusive() cleaned up (stale atomic-write temps)
        self._snapshot: dict[str, Any] | None = None  # see snapshot()

    # ------------------------------------------------------------------ layout
    @staticmethod
    def shard_name(index: int) -> str:
        return f"shard_{int(index):05d}"

    def iteration_dir(self, k: int) -> Path:
        return self.root / f"iter_{int(k):03d}"

    def tasks_dir(self, k: int) -> Path:
        return self.iteration_dir(k) / "tasks"

    def trajectories_dir(self, k: int) -> Path:
        return self.iteration_dir(k) / "trajectories"

    def targets_dir(self, k: int) -> Path:
        return self.iteration_dir(k) / "targets"

    def checkpoint_path(self, k: int) -> Path:
        return self.iteration_dir(k) / "checkpoint.pt"

    def training_path(self, k: int) -> Path:
        return self.iteration_dir(k) / "training.json"

    def evaluation_dir(self) -> Path:
        return self.root / "evaluation"

    def evaluation_file(self, kind: str, prefix: str = "") -> Path:
        """evaluation/<prefix>results.json ('results') or <prefix>errors.npz ('errors')."""
        names = {"results": "results.json", "errors": "errors.npz"}
        if kind not in names:
            raise RunDirError(f"evaluation file kind {kind!r}: expected one of {sorted(names)}")
        return self.evaluation_dir() / f"{prefix}{names[kind]}"

    def evaluation_sets(self, prefix: str = "") -> list[str]:
        """Names of the evaluation solve sets (evaluation/<name>/) that start with `prefix`, sorted."""
        folder = self.evaluation_dir()
        return sorted(p.name for p in folder.glob(f"{prefix}*") if p.is_dir()) if folder.is_dir() else []

    def report_dir(self) -> Path:
        """Where `gtl report` writes report.md and its figures by default."""
        return self.root / "report"

    def job_log_dir(self) -> Path:
        """Where a plain sbatch array script (`gtl submit`) sends its jobs' stdout and stderr."""
        return self.root / JOB_LOGS

    def job_script_path(self, k: int) -> Path:
        """The plain sbatch array script `gtl submit` writes for iteration k (without --print-script)."""
        return self.job_log_dir() / f"submit_iter_{int(k):03d}.sbatch"

    @property
    def config_file(self) -> Path:
        """config.yaml: the readable copy of the run's config (the manifest holds the run's own)."""
        return self.root / CONFIG_YAML

    def retire_targets(self, k: int) -> Path | None:
        """Move iteration k's published targets aside (`targets.stale-<time>`: kept, never overwritten)
        before a retrained W^k publishes new ones; returns where they went (None: there were none)."""
        old = self.targets_dir(k)
        if not old.exists():
            return None
        new = old.with_name(f"targets.stale-{time.strftime('%Y%m%dT%H%M%S')}")
        old.rename(new)
        return new

    def locate(self, path: str | os.PathLike) -> tuple[int, str, int] | None:
        """(iteration, kind, shard index) of an iteration shard of this run (iter_NNN/<kind>/shard_NNNNN.parquet),
        or None for any other path."""
        try:
            rel = Path(path).absolute().relative_to(self.root).parts
        except ValueError:
            return None
        m = _SHARD_RE.match(rel[2]) if len(rel) == 3 else None
        if m is None or not _ITER_RE.match(rel[0]) or rel[1] not in SHARD_KINDS:
            return None
        return int(rel[0][5:]), rel[1], int(m.group(1))

    def control_checkpoint_path(self, k_max: int, steps: int = 0) -> Path:
        """The equal-data Regression control of iterations 0..k_max (trained by the evaluation for
        `steps` gradient steps; 0 = the config's budget)."""
        suffix = f"_steps{int(steps)}" if steps else ""
        return self.evaluation_dir() / f"control_regression_upto_{int(k_max):03d}{suffix}.pt"

    def shard_path(self, k: int, kind: str, index: int, ext: str = "parquet") -> Path:
        """e.g. shard_path(0, 'trajectories', 3, 'mcap') -> iter_000/trajectories/shard_00003.mcap"""
        return self.shards_of(k, kind).path(index).with_suffix(f".{ext}")

    def shards_of(self, k: int, kind: str) -> "ShardFolder":
        """The task, trajectory or target shards of iteration k (targets of k are the tasks of k+1)."""
        folder = dict(zip(SHARD_KINDS, (self.tasks_dir, self.trajectories_dir, self.targets_dir)))
        if kind not in folder:
            raise RunDirError(f"shard kind {kind!r}: expected one of {sorted(folder)}")
        return ShardFolder(self, k, kind, folder[kind](k))

    def evaluation_shards(self, name: str, kind: str, iteration: int) -> "ShardFolder":
        """Shards of one evaluation set (e.g. 'originals'): evaluation/<name>/<kind>/."""
        if kind not in ("tasks", "trajectories"):
            raise RunDirError(f"evaluation shard kind {kind!r}: expected tasks or trajectories")
        return ShardFolder(self, iteration, kind, self.evaluation_dir() / name / kind)

    def checkpoint(self, k: int, verify: bool = True) -> Path:
        """W^k's checkpoint, verified against the manifest (a run without an entry predates it)."""
        path = self.checkpoint_path(k)
        if not path.is_file():
            raise RunDirError(f"{path}: no checkpoint of iteration {k} (train it first)")
        if verify:
            from .checkpoints import verify_checkpoint

            entry = self.verify(path, required=False)
            verify_checkpoint(path, self._recovery(entry or {"kind": "checkpoint", "iteration": k}))
        return path

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST

    def exists(self) -> bool:
        return self.manifest_path.exists()

    # ---------------------------------------------------------------- manifest
    def run_files(self) -> list[str]:
        """Names of the run files in the folder (config.yaml, iter_*, evaluation, the previous manifest)."""
        if not self.root.is_dir():
            return []
        return sorted({p.name for pattern in RUN_FILES for p in self.root.glob(pattern)})

    def _repair_hint(self) -> str:
        return f"`gtl repair {self.root}` restores the previous manifest or rebuilds one from the verified files"

    def load(self) -> dict[str, Any]:
        """The manifest as a dict, its checksum verified (RunDirError if the run was never created, or
        its manifest was lost or is corrupt: the message says how to recover)."""
        try:
            text = self.manifest_path.read_text()
        except FileNotFoundError:
            found = self.run_files()
            if found:
                raise RunDirError(f"{self.root}: holds run files ({', '.join(found[:4])}) but no {MANIFEST}: the "
                                  f"manifest was lost; {self._repair_hint()}") from None
            raise RunDirError(f"{self.root}: not a run directory (no {MANIFEST}); create it with "
                              f"`gtl submit --config CONFIG --run-dir {self.root}` or "
                              f"`gtl run --config CONFIG --run-dir {self.root}`") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise RunDirError(f"{self.manifest_path}: unreadable manifest ({type(exc).__name__}); "
                              f"{self._repair_hint()}") from None
        return self._parse(text, self.manifest_path)

    def _parse(self, text: str, path: Path) -> dict[str, Any]:
        try:
            manifest = json.loads(text)
        except ValueError as exc:
            raise RunDirError(f"{path}: corrupt manifest (not JSON: {str(exc)[:100]}); {self._repair_hint()}") from None
        if not isinstance(manifest, dict) or not isinstance(manifest.get("shards"), dict) \
                or not isinstance(manifest.get("iterations"), dict) or not isinstance(manifest.get("config"), dict):
            raise RunDirError(f"{path}: corrupt manifest (not a gtl run manifest); {self._repair_hint()}")
        version = manifest.get("format_version")
        if not isinstance(version, int) or version > MANIFEST_VERSION:
            raise RunDirError(f"{path}: manifest format_version {str(version)[:20]}, this code reads up to "
                              f"{MANIFEST_VERSION}")
        if version >= 2 or CHECKSUM_KEY in manifest:
            if manifest.get(CHECKSUM_KEY) != manifest_checksum(manifest):
                raise RunDirError(f"{path}: corrupt manifest (its checksum differs from its content: a flipped or "
                                  f"edited byte); {self._repair_hint()}")
        outside = next((rel for rel in manifest["shards"] if not _inside(rel)), None)
        if outside is not None:
            raise RunDirError(f"{path}: the manifest names {outside[:200]!r}, a file outside the run directory "
                              "(refused: a manifest records only the run's own files)")
        return manifest

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / LOCK, "a+") as lock:
            fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(lock.fileno(), fcntl.LOCK_UN)

    @contextlib.contextmanager
    def exclusive(self) -> Iterator["RunDir"]:
        """Hold the run's exclusive lock for a whole command that writes into the run.

        A non-blocking flock on RUN_DIR/.run.lock: a second command on the same run refuses at once
        with RunLockedError naming the holder (its pid, host, command, which the holder writes into
        the lock file). The kernel drops the lock when the holder dies, however it dies, so a crash
        never leaves the run locked (spawned workers do not inherit the descriptor). Re-entrant in a
        process. Creates the run folder: callers validate a new run's config first.

        On the first acquisition, temporaries of a killed writer (`.<name>.<random>.tmp`, see
        storage/atomic.py) are removed: no other command writes into the run while the lock is held,
        so a temporary older than the acquisition that no live process holds open is stale.
        """
        self.root.mkdir(parents=True, exist_ok=True)
        key = (os.getpid(), str((self.root / RUN_LOCK).resolve()))
        with _HELD_GUARD:
            held = _HELD.get(key)
            if held is not None:
                held[1] += 1
        if held is not None:
            try:
                yield self
            finally:
                with _HELD_GUARD:
                    held[1] -= 1
            return
        lock = open(self.root / RUN_LOCK, "a+")
        try:
            fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _lock_holder(lock)
            lock.close()
            raise RunLockedError(self.root, holder) from None
        acquired = time.time()
        try:
            lock.seek(0)
            lock.truncate()
            lock.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": _now(),
                                   "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:500]}) + "\n")
            lock.flush()
            with _HELD_GUARD:
                _HELD[key] = [lock, 1]
            self.removed_temporaries = self._remove_stale_temporaries(acquired)
            yield self
        finally:
            with _HELD_GUARD:
                _HELD.pop(key, None)
            with contextlib.suppress(OSError):
                lock.seek(0)
                lock.truncate()
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)
            lock.close()

    def _remove_stale_temporaries(self, before: float) -> list[Path]:
        """Delete atomic-write temporaries older than `before` that no live process has open."""
        candidates = []
        for folder, _dirs, files in os.walk(self.root):
            for name in files:
                if _TEMP_RE.match(name):
                    path = Path(folder) / name
                    with contextlib.suppress(OSError):
                        if path.lstat().st_mtime < before:
                            candidates.append(path)
        busy = _open_by_live_process({os.path.realpath(p) for p in candidates})
        removed = []
        for path in candidates:
            if os.path.realpath(path) not in busy:
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                    removed.append(path)
        return removed

    def _save(self, manifest: dict[str, Any]) -> None:
        manifest["updated"] = _now()
        manifest["format_version"] = MANIFEST_VERSION
        manifest[CHECKSUM_KEY] = manifest_checksum(manifest)
        self._keep_previous()
        atomic_write_bytes(self.manifest_path, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())
        if self._snapshot is not None:
            self._snapshot = manifest  # this process's own updates stay visible inside snapshot()

    def _keep_previous(self) -> None:
        """The current manifest becomes manifest.json.prev (a hard link renamed into place: atomic and
        free of copies). Every update reads (and so verifies) the manifest before it saves."""
        if not self.manifest_path.is_file():
            return
        link = self.root / f".{MANIFEST_PREV}.{os.getpid()}.link.tmp"
        with contextlib.suppress(FileNotFoundError):
            link.unlink()
        try:
            os.link(self.manifest_path, link)
        except OSError:  # no hard links here: a copy
            atomic_write_bytes(self.root / MANIFEST_PREV, self.manifest_path.read_bytes())
            return
        os.replace(link, self.root / MANIFEST_PREV)

    def repair(self) -> str:
        """Recover a lost or corrupt manifest (what `gtl repair` runs); returns what was done.

        A good manifest is left alone. Otherwise the previous version (manifest.json.prev, one update
        behind: files recorded after it no longer match and are recomputed) is restored when it is
        intact; failing that, a manifest is rebuilt from the files: the config from config.yaml, every
        shard that reads back whole (Parquet page checksums verified) recorded, the others moved
        aside, and an iteration with a training record counted as done (the next `gtl iteration`
        re-verifies every finished iteration and recomputes what is missing)."""
        with self._locked():
            try:
                self.load()
                return f"{self.manifest_path}: intact, nothing to repair"
            except RunDirError:
                pass
            prev = self.root / MANIFEST_PREV
            if prev.is_file():
                try:
                    text = prev.read_text()
                    self._parse(text, prev)
                except (RunDirError, OSError, UnicodeDecodeError):
                    pass
                else:
                    self._set_aside(self.manifest_path)
                    atomic_write_bytes(self.manifest_path, text.encode())
                    return f"{self.manifest_path}: restored the previous version ({prev.name})"
            return self._rebuild()

    def _set_aside(self, path: Path) -> None:
        if path.exists():
            os.replace(path, path.with_name(f"{path.name}.stale-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"))

    def _rebuild(self) -> str:
        import yaml

        from .errors import ShardError
        from .parquet_shards import read_task_shard, read_trajectory_shard

        cfg_path = self.root / CONFIG_YAML
        if not cfg_path.is_file():
            raise RunDirError(f"{self.root}: no {MANIFEST}, no {MANIFEST_PREV} and no {CONFIG_YAML}: nothing to "
                              "rebuild a run from")
        try:
            config = yaml.safe_load(cfg_path.read_text())
        except (yaml.YAMLError, UnicodeDecodeError, OSError) as exc:
            raise RunDirError(f"{cfg_path}: unreadable ({type(exc).__name__}); cannot rebuild the manifest") from None
        if not isinstance(config, dict):
            raise RunDirError(f"{cfg_path}: not a config mapping; cannot rebuild the manifest")
        self._set_aside(self.manifest_path)
        manifest = {"format_version": MANIFEST_VERSION, "created": _now(), "config": _jsonable(config, "config"),
                    "config_sha256": sha256_file(cfg_path), "iterations": {}, "shards": {},
                    "rebuilt": _now()}
        recorded, set_aside = 0, []
        folders = [(p, int(p.name[5:])) for p in sorted(self.root.glob("iter_*")) if p.name[5:].isdigit()]
        for folder, k in folders:
            for kind in ("tasks", "trajectories", "targets"):
                for path in sorted((folder / kind).glob("shard_*.parquet")):
                    try:
                        if kind == "trajectories":
                            rows = len(read_trajectory_shard(path)[1])
                        else:
                            rows = len(read_task_shard(path)[1])
                    except ShardError:
                        self._set_aside(path)
                        set_aside.append(path.name)
                        continue
                    entries = [(path, kind, rows)]
                    mcap = path.with_suffix(".mcap")
                    if kind == "trajectories" and mcap.is_file():
                        entries.append((mcap, "mcap", rows))
                    for p, kd, n in entries:
                        manifest["shards"][p.relative_to(self.root).as_posix()] = {
                            "iteration": k, "kind": kd, "rows": n, "sha256": sha256_file(p),
                            "bytes": p.stat().st_size, "extra": {"rebuilt": True}, "time": _now()}
                        recorded += 1
            ckpt = self.checkpoint_path(k)
            if ckpt.is_file() and self.training_path(k).is_file():
                manifest["shards"][ckpt.relative_to(self.root).as_posix()] = {
                    "iteration": k, "kind": "checkpoint", "rows": 0, "sha256": sha256_file(ckpt),
                    "bytes": ckpt.stat().st_size, "extra": {"rebuilt": True}, "time": _now()}
                manifest["iterations"][str(k)] = {"state": DONE, "history": [{"state": DONE, "time": _now()}],
                                                  "rebuilt": True}
        self._save(manifest)
        aside = f", {len(set_aside)} unreadable shard(s) moved aside" if set_aside else ""
        return (f"{self.manifest_path}: rebuilt from the files ({recorded} file(s) recorded{aside}; iterations "
                f"counted as done: {sorted(int(k) for k in manifest['iterations'])}); the config is {cfg_path}'s")

    @contextlib.contextmanager
    def snapshot(self) -> Iterator["RunDir"]:
        """Many lookups, one read: inside, shard_entry / shard_is_complete / verify / shards / recorded
        read one parsed copy of the manifest (kept current by this process's own updates) instead of
        parsing the whole file again each time; a loop over every shard of a large run (solve_stage's
        check of what is finished) is otherwise quadratic. Updates by other processes meanwhile are not
        seen: use it where the run lock keeps them out."""
        outer = self._snapshot
        self._snapshot = self.load()
        try:
            yield self
        finally:
            self._snapshot = outer

    def _read(self) -> dict[str, Any]:
        return self._snapshot if self._snapshot is not None else self.load()

    @contextlib.contextmanager
    def _update(self) -> Iterator[dict[str, Any]]:
        """Locked read-modify-write of the manifest."""
        with self._locked():
            manifest = self.load()
            yield manifest
            self._save(manifest)

    def create(self, config_dict: dict[str, Any], config_yaml_text: str) -> dict[str, Any]:
        """Start a run (or resume one with the same config); a different config raises RunDirError."""
        config = _jsonable(config_dict, "config")
        with self._locked():
            if self.exists():
                manifest = self.load()
                old = manifest.get("config", {})
                # where a run executes is not part of its meaning (docs/cluster.md)
                differing = sorted(k for k in set(old) | set(config)
                                   if k != "execution" and old.get(k) != config.get(k))
                if differing:
                    raise RunDirError(f"{self.root} already holds a run with a different config; differing keys: {differing}")
                return manifest
            found = self.run_files()
            if found:  # a run whose manifest was lost: never start a new one over its files
                raise RunDirError(f"{self.root}: holds run files ({', '.join(found[:4])}) but no {MANIFEST}: refusing "
                                  f"to start a new run over them; {self._repair_hint()}")
            atomic_write_bytes(self.root / CONFIG_YAML, config_yaml_text.encode())
            manifest = {"format_version": MANIFEST_VERSION, "created": _now(), "config": config,
                        "config_sha256": sha256_file(self.root / CONFIG_YAML), "iterations": {}, "shards": {}}
            self._save(manifest)
            return manifest

    def config(self) -> StoredConfig:
        """The run's config snapshot (a StoredConfig: parse_config then knows it came from a run dir)."""
        return StoredConfig(self.load()["config"])

    def verify_config_yaml(self) -> Path:
        """config.yaml checked against the digest the manifest recorded at creation (CorruptShardError
        if it was edited: the run's config is the manifest's, config.yaml only its readable copy)."""
        path = self.root / CONFIG_YAML
        digest = self.load().get("config_sha256")
        if digest is None:
            return path  # a run created before the digest was recorded
        if not path.is_file():
            raise CorruptShardError(path, "is missing (the run's config snapshot)")
        if sha256_file(path) != digest:
            raise CorruptShardError(path, "differs from the config the run was created with (edited after the run "
                                          "started: a run's config is fixed; start a new run directory for another)")
        return path

    # ------------------------------------------------------------------ shards
    def _relative(self, path: str | os.PathLike) -> str:
        p = Path(path)
        p = p if p.is_absolute() else self.root / p
        try:
            return p.resolve().relative_to(self.root.resolve()).as_posix()
        except ValueError:
            raise RunDirError(f"{path} is outside the run directory {self.root}") from None

    def record_shard(self, iteration: int, kind: str, path: str | os.PathLike, rows: int,
                     extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Record a finished file (its sha256 now) in the manifest; re-recording is harmless.

        `path` may be absolute or relative to the run root (not to the working directory); the
        manifest stores it relative to the root so a run folder can be moved.
        """
        return self.record_shards([(iteration, kind, path, rows, extra)])[0]

    def record_shards(self, items: list[tuple[int, str, str | os.PathLike, int, dict[str, Any] | None]]
                      ) -> list[dict[str, Any]]:
        """`record_shard` for several files, (iteration, kind, path, rows, extra) each, in one locked
        read-modify-write: the manifest is rewritten whole on every update, so an update costs in
        proportion to its size; recording the files that land together at once keeps that cost per
        file down in a large run (docs/cluster.md)."""
        staged = []
        for iteration, kind, path, rows, extra in items:
            rel = self._relative(path)
            full = self.root / rel
            if not full.is_file():
                raise RunDirError(f"record_shard: {full} does not exist")
            if kind == "checkpoint":  # a checkpoint carries its own digest (storage/checkpoints.py)
                from .checkpoints import seal_checkpoint

                seal_checkpoint(full)
            staged.append((rel, {"iteration": int(iteration), "kind": str(kind), "rows": int(rows),
                                 "sha256": sha256_file(full), "bytes": full.stat().st_size,
                                 "extra": _jsonable(extra or {}, "record_shard extra")}))
        out = []
        with self._locked():
            manifest = self.load()
            changed = False
            for rel, entry in staged:
                entry.update(self._provenance(manifest, rel, entry["kind"]))
                old = manifest["shards"].get(rel)
                if old and all(old.get(k) == v for k, v in entry.items()):
                    out.append(old)  # unchanged: no write, original time kept
                    continue
                entry["time"] = _now()
                manifest["shards"][rel] = entry
                out.append(entry)
                changed = True
            if changed:
                self._save(manifest)
        return out

    @staticmethod
    def input_of(manifest: dict[str, Any], rel: str) -> str | None:
        """The task shard a trajectory shard was solved from, as a manifest key (None if unknown):
        `<folder>/tasks/<name>` beside `<folder>/trajectories/<name>` (fresh tasks, evaluation sets),
        else the targets iteration k-1 published for iteration k (guided tasks)."""
        parts = rel.split("/")
        if len(parts) < 3 or parts[-2] != "trajectories" or not parts[-1].endswith(".parquet"):
            return None
        sibling = "/".join([*parts[:-2], "tasks", parts[-1]])
        if sibling in manifest["shards"]:
            return sibling
        head = parts[0]
        if len(parts) == 3 and head.startswith("iter_") and head[5:].isdigit() and int(head[5:]) > 0:
            targets = f"iter_{int(head[5:]) - 1:03d}/targets/{parts[-1]}"
            if targets in manifest["shards"]:
                return targets
        return None

    def _provenance(self, manifest: dict[str, Any], rel: str, kind: str) -> dict[str, Any]:
        """What a trajectory shard was made from: its input shard's sha256 (as read now, which must be
        the one the manifest recorded: an output solved from a changed input is refused) and the
        digest of the run's config. `shard_is_complete` compares them with the current entries, so an
        output whose input was republished differently is recomputed, never trained on."""
        if kind != "trajectories":
            return {}
        out: dict[str, Any] = {"config_sha256": config_digest(
            {k: v for k, v in manifest["config"].items() if k != "execution"})}
        src = self.input_of(manifest, rel)
        if src is not None:
            full, entry = self.root / src, manifest["shards"][src]
            digest = sha256_file(full) if full.is_file() else None
            if digest != entry["sha256"]:
                raise CorruptShardError(self.root / rel, f"was solved from {full}, which no longer matches the "
                                                         "manifest (changed or missing): not recorded; the next "
                                                         "`gtl iteration` republishes the input and solves it again")
            out["inputs"] = {src: digest}
        return out

    def inputs_match(self, entry: dict[str, Any], manifest: dict[str, Any] | None = None) -> bool:
        """True when the inputs an output entry recorded are still the manifest's (and the config too)."""
        manifest = manifest if manifest is not None else self._read()
        for src, digest in (entry.get("inputs") or {}).items():
            current = manifest["shards"].get(src)
            if current is None or current.get("sha256") != digest:
                return False
        want = entry.get("config_sha256")
        if want is not None and want != config_digest(
                {k: v for k, v in manifest["config"].items() if k != "execution"}):
            return False
        return True

    def shard_entry(self, path: str | os.PathLike) -> dict[str, Any] | None:
        return self._read()["shards"].get(self._relative(path))

    def shard_is_complete(self, iteration: int, kind: str, path: str | os.PathLike) -> bool:
        """True when the file exists and matches its manifest entry (so it need not be recomputed)."""
        entry = self.shard_entry(path)
        full = self.root / self._relative(path)
        if entry is None or entry["iteration"] != int(iteration) or entry["kind"] != kind or not full.is_file():
            return False
        if not self.inputs_match(entry):  # made from an input that was since replaced: stale
            return False
        if kind == "mcap":  # a side file is as current as its Parquet shard (present, same inputs)
            parquet = full.with_suffix(".parquet")
            pentry = self.shard_entry(parquet)
            if pentry is None or not parquet.is_file() or parquet.stat().st_size != pentry["bytes"] \
                    or not self.inputs_match(pentry):
                return False
        return full.stat().st_size == entry["bytes"] and sha256_file(full) == entry["sha256"]

    def prepare_shard(self, iteration: int, kind: str, path: str | os.PathLike) -> bool:
        """True if the shard must be (re)computed. A stale file there (missing from or disagreeing
        with the manifest) is renamed to <name>.stale-<time> so the overwrite=False write that
        follows cannot clash with it, and nothing is silently lost."""
        if self.shard_is_complete(iteration, kind, path):
            return False
        full = self.root / self._relative(path)
        if full.exists():
            os.replace(full, full.with_name(f"{full.name}.stale-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}"))
        return True

    def verify(self, path: str | os.PathLike, required: bool = True) -> dict[str, Any] | None:
        """Check a finished file against its manifest entry before anyone reads it.

        Raises CorruptShardError when size or sha256 differ (a flipped byte, a truncation), or when
        `required` and the file was never recorded. Returns the entry."""
        entry = self.shard_entry(path)
        full = self.root / self._relative(path)
        if entry is None:
            if required:
                raise CorruptShardError(full, "is not recorded in the manifest (unfinished, or written by hand)")
            return None
        if not full.is_file():
            raise CorruptShardError(full, "is recorded in the manifest but missing")
        if not self.inputs_match(entry):
            raise CorruptShardError(full, f"was made from {', '.join(entry.get('inputs') or ['another config'])}, "
                                          "which changed since: stale; the next `gtl iteration` solves it again")
        if full.stat().st_size != entry["bytes"] or sha256_file(full) != entry["sha256"]:
            raise CorruptShardError(full, f"checksum differs from the manifest's (recorded {entry.get('time')}); "
                                          f"the file is corrupt: {self._recovery(entry)}")
        return entry

    def _recovery(self, entry: dict[str, Any]) -> str:
        """What recomputes a corrupt file of this kind."""
        if entry.get("kind") == "checkpoint":
            return (f"`gtl train --run-dir {self.root} --iteration {entry.get('iteration')}` retrains it "
                    "(`gtl iteration` refuses to go on until then)")
        return "the next `gtl iteration` moves it aside and recomputes it"

    def shards(self, iteration: int | None = None, kind: str | None = None) -> dict[str, dict[str, Any]]:
        """Manifest entries (relative path -> entry), optionally filtered."""
        return {rel: e for rel, e in self._read()["shards"].items()
                if (iteration is None or e["iteration"] == iteration) and (kind is None or e["kind"] == kind)}

    # -------------------------------------------------------------- iterations
    def set_iteration_state(self, k: int, state: str, **info: Any) -> dict[str, Any]:
        """Move iteration k to `state` ('solving', 'training', 'done', ...); info is merged in."""
        if not isinstance(state, str) or not state:
            raise RunDirError(f"iteration state must be a non-empty string, got {state!r}")
        info = _jsonable(info, "iteration info")
        with self._update() as manifest:
            it = manifest["iterations"].setdefault(str(int(k)), {"history": []})
            now = _now()
            it.update(info)
            it["state"] = state
            it["updated"] = now
            it["history"].append({"state": state, "time": now})
            return it

    def iteration_state(self, k: int) -> str | None:
        return self.load()["iterations"].get(str(int(k)), {}).get("state")

    def completed_iterations(self) -> list[int]:
        return sorted(int(k) for k, v in self.load()["iterations"].items() if v.get("state") == DONE)

    def next_iteration(self) -> int:
        """The first iteration (from 0) that is not done: where a resumed run continues."""
        done = set(self.completed_iterations())
        k = 0
        while k in done:
            k += 1
        return k


def find_run(path: str | os.PathLike, levels: int = 5) -> RunDir | None:
    """The run directory a file lies in (the nearest of its parents with a manifest), or None."""
    for parent in list(Path(path).absolute().parents)[:levels]:
        if (parent / MANIFEST).is_file():
            return RunDir(parent)
    return None


def config_above(path: str | os.PathLike) -> Path | None:
    """The nearest config.yaml in the parents of `path` (a task shard's run, or a folder a user laid out)."""
    for parent in Path(path).absolute().parents:
        if (parent / CONFIG_YAML).exists():
            return parent / CONFIG_YAML
    return None


def trajectory_shards_under(path: str | os.PathLike) -> tuple[list[Path], int]:
    """The trajectory shards of a shard file, a folder of shards or a run (task and target shards
    left out), and how many shard files were found in all."""
    path = Path(path)
    found = sorted(path.rglob("shard_*.parquet")) if path.is_dir() else [path]
    return [p for p in found if "tasks" not in p.parts and "targets" not in p.parts], len(found)


def default_trajectory_path(task_shard: str | os.PathLike) -> Path:
    """Where a worker writes the solution of a task shard given alone: inside a run, the trajectory
    shard of the iteration that solves it (targets of k are solved by iteration k+1); elsewhere
    ../trajectories/<name> next to the shard's folder."""
    shard = Path(task_shard)
    rd = find_run(shard)
    where = rd.locate(shard) if rd is not None else None
    if where is not None:
        k, kind, i = where
        return rd.shards_of(k + 1 if kind == "targets" else k, "trajectories").path(i)
    return shard.parent.parent / "trajectories" / shard.name


def verify_in_run(path: str | os.PathLike) -> dict[str, Any] | None:
    """What every reader of a single file given by the user runs first: where the file lies in a run
    directory, check it against the manifest (CorruptShardError on a mismatch, RunDirError on a
    corrupt manifest). Returns the entry, or None outside a run or for a file the run never recorded."""
    rd = find_run(path)
    return rd.verify(path, required=False) if rd is not None else None


class ShardFolder:
    """One folder of numbered shards, recorded in the manifest under (iteration, kind).

    The only place that names shard files: `path(i)` is the Parquet file, `mcap_path(i)` its
    Foxglove side file. `recorded()` lists what the manifest says is finished, so a half-written or
    foreign file in the folder is never read; `verified()` checks each file's checksum first.
    """

    def __init__(self, run_dir: RunDir, iteration: int, kind: str, folder: Path):
        self.run_dir, self.iteration, self.kind, self.folder = run_dir, int(iteration), kind, Path(folder)

    def __repr__(self) -> str:
        return f"ShardFolder({self.folder}, iteration={self.iteration}, kind={self.kind!r})"

    def path(self, index: int) -> Path:
        return self.folder / f"{RunDir.shard_name(index)}.parquet"

    @staticmethod
    def mcap_path_of(parquet: str | os.PathLike) -> Path:
        return Path(parquet).with_suffix(".mcap")

    def mcap_path(self, index: int) -> Path:
        return self.mcap_path_of(self.path(index))

    def is_complete(self, index: int) -> bool:
        return self.run_dir.shard_is_complete(self.iteration, self.kind, self.path(index))

    def mcap_is_complete(self, index: int) -> bool:
        return self.run_dir.shard_is_complete(self.iteration, "mcap", self.mcap_path(index))

    def prepare(self, index: int) -> bool:
        """True if shard `index` must be (re)computed; a stale file is moved aside first."""
        return self.run_dir.prepare_shard(self.iteration, self.kind, self.path(index))

    def prepare_mcap(self, index: int) -> bool:
        return self.run_dir.prepare_shard(self.iteration, "mcap", self.mcap_path(index))

    def record(self, path: str | os.PathLike, rows: int, extra: dict[str, Any] | None = None) -> None:
        self.run_dir.record_shard(self.iteration, self.kind, path, rows, extra=extra)

    def record_mcap(self, parquet: str | os.PathLike, rows: int) -> None:
        self.run_dir.record_shard(self.iteration, "mcap", self.mcap_path_of(parquet), rows)

    def adopt(self, src: "ShardFolder") -> int:
        """Copy another run's finished shards of a folder (each verified, with its MCAP side file when
        that is finished too) into this one and record them; shards already finished here are kept.
        Why: several runs with the same problem and test split need the same original optima, which
        cost as much to solve as everything else (the caller checks that they are the same tasks).
        Returns how many shards were copied."""
        import shutil

        copied = []
        for path in src.verified():
            entry = src.run_dir.shard_entry(path)
            dst = self.folder / path.name
            if self.run_dir.shard_is_complete(self.iteration, self.kind, dst):
                continue
            self.run_dir.prepare_shard(self.iteration, self.kind, dst)
            with atomic_path(dst) as tmp:
                shutil.copyfile(path, tmp)
            items = [(self.iteration, self.kind, dst, entry["rows"], entry.get("extra"))]
            mcap = self.mcap_path_of(path)
            if src.run_dir.shard_is_complete(src.iteration, "mcap", mcap):
                self.run_dir.prepare_shard(self.iteration, "mcap", self.mcap_path_of(dst))
                with atomic_path(self.mcap_path_of(dst)) as tmp:
                    shutil.copyfile(mcap, tmp)
                items.append((self.iteration, "mcap", self.mcap_path_of(dst), entry["rows"], None))
            recorded = self.run_dir.record_shards(items)
            if recorded[0]["sha256"] != entry["sha256"]:  # the copy must be what the source vouched for
                raise CorruptShardError(dst, f"copied from {path} but its checksum differs from the source's")
            copied.append(dst)
        return len(copied)

    def recorded(self) -> list[Path]:
        """Finished shards of this folder according to the manifest, in index order."""
        prefix = self.run_dir._relative(self.folder) + "/"
        rels = [rel for rel, e in self.run_dir._read()["shards"].items()
                if rel.startswith(prefix) and "/" not in rel[len(prefix):] and e["kind"] == self.kind
                and e["iteration"] == self.iteration]
        return sorted(self.run_dir.root / rel for rel in rels)

    def verified(self) -> list[Path]:
        """`recorded()`, each checked against its checksum (CorruptShardError names the first bad file)."""
        paths = self.recorded()
        for p in paths:
            self.run_dir.verify(p)
        return paths

    def read_trajectories(self):
        """Every finished trajectory shard of the folder, verified, as one TrajectoryBatch."""
        from .batches import TrajectoryBatch
        from .parquet_shards import read_trajectory_shard

        paths = self.verified()
        if not paths:
            raise RunDirError(f"{self.folder}: no finished trajectory shards")
        return TrajectoryBatch.concat([read_trajectory_shard(p)[1] for p in paths])

    def read_tasks(self):
        """Every finished task (or target) shard of the folder, verified: [(meta, TaskBatch)]."""
        from .parquet_shards import read_task_shard

        return [read_task_shard(p) for p in self.verified()]
