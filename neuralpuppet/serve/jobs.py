"""Training as a background job of the server: one ``neuralpuppet train`` process at a time.

The job is a child process, not a thread: it has its own interpreter (no lock shared with the
page's solves), it stops the way a terminal run stops (SIGTERM: it finishes its step, writes
its checkpoint and exits; ``--resume`` continues), and a crash in it cannot take the server
down. The page follows it through the files the trainer writes anyway:
``RUN/progress.json`` (:func:`~neuralpuppet.utils.run_folder.write_progress`, at least every
``--preview-seconds``) and ``RUN/preview_latest.png``; its log (stderr) goes to ``RUN/../train.log``.

One writer per run: while a job trains, ``RUN.lock`` beside the run folder (not in it: the
trainer wants a new run folder empty) holds the trainer's PID and its start time. A job is
refused (:class:`RunLocked`) while the lock names a live process; a lock whose process is gone
is stale and removed. A server killed while training leaves its trainer running and the lock in
place: the next server re-attaches to it (:meth:`JobRunner.attach`), follows and stops it.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from neuralpuppet.errors import InputError
from neuralpuppet.utils import run_folder

#: seconds between live previews of a job started from the page (the page polls every second)
PREVIEW_SECONDS = 2.5


class JobBusy(InputError):
    """A second training job was asked for while one runs."""


class RunLocked(JobBusy):
    """The run is being written by another live process (its lock names it)."""


LOCK_SUFFIX = ".lock"


def lock_path(run_dir: Path) -> Path:
    """``RUN.lock``, beside the run folder."""
    run_dir = Path(run_dir)
    return run_dir.with_name(run_dir.name + LOCK_SUFFIX)


def _proc_stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/PID/stat`` after the command name (state first), or None where
    there is no /proc (not Linux) or no such process."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text[text.rfind(")") + 1:].split()


def process_token(pid: int) -> str | None:
    """The start time of process ``pid`` (clock ticks since boot, Linux), so that a PID the
    system reused for another process is not taken for the trainer; None where unknown."""
    fields = _proc_stat(pid)
    return fields[19] if fields is not None and len(fields) > 19 else None


def process_alive(pid: int, token: str | None = None) -> bool:
    """True when ``pid`` runs (not a zombie) and, where ``token`` and /proc are there, is the
    process that token was read from."""
    if not isinstance(pid, int) or pid <= 0 or os.name == "nt":  # (Windows: signal 0 is CTRL_C_EVENT; no lock)
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    except OSError:
        return False
    fields = _proc_stat(pid)
    if fields is None:
        return not Path("/proc/self/stat").exists()  # Linux and no such entry: it ended meanwhile
    if fields[0] == "Z":
        return False
    return token is None or len(fields) <= 19 or fields[19] == token


def lock_holder(run_dir: Path) -> dict | None:
    """The lock of ``run_dir`` (``{"pid", "token", "command"}``) when its process is alive;
    None when there is no lock, and a stale lock (its process gone) is removed."""
    path = lock_path(run_dir)
    doc = _read(path)
    if doc is None:
        try:
            age = time.time() - path.stat().st_mtime
        except OSError:
            return None
        if age < 5:  # being written this moment (see _claim): held
            return {"pid": None, "command": []}
        path.unlink(missing_ok=True)  # half-written by a process that died: stale
        return None
    if isinstance(doc, dict) and process_alive(doc.get("pid"), doc.get("token")):
        return doc
    path.unlink(missing_ok=True)
    return None


def _claim(path: Path, doc: dict) -> bool:
    """Create ``path`` holding ``doc`` unless it exists (atomically: O_EXCL)."""
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        json.dump(doc, f)
    return True


def _write_lock(path: Path, doc: dict) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(doc))
    os.replace(tmp, path)


def locked_message(run_dir: Path, holder: dict) -> str:
    return (f"the run {run_dir} is being written by another process (pid {holder.get('pid')}, see "
            f"{lock_path(run_dir).name}): stop it first, or wait for it to finish")


@dataclass
class TrainingJob:
    """One training process and what it was asked to do.

    Attributes:
        project: the project's name (the page's key); run_dir: its run folder.
        command: the argument list (``sys.executable -m neuralpuppet train ...``).
        resume: True when this job continues a stopped run.
    """

    project: str
    run_dir: Path
    command: list[str]
    log: Path
    resume: bool = False
    process: subprocess.Popen | None = None
    stop_asked: bool = False
    #: a trainer this server did not start (left running by a server that was killed): its PID
    #: and start-time token, from the run's lock
    attached_pid: int | None = None
    attached_token: str | None = None

    def start(self) -> None:
        """Take the run's lock, start the trainer, write its PID into the lock; the lock goes
        when the trainer exits.

        Raises:
            RunLocked: another live process holds the run's lock.
        """
        lock = lock_path(self.run_dir)
        lock.parent.mkdir(parents=True, exist_ok=True)
        claim = {"pid": os.getpid(), "token": process_token(os.getpid()), "command": "starting"}
        if not _claim(lock, claim):
            holder = lock_holder(self.run_dir)  # removes a stale lock
            if holder is not None or not _claim(lock, claim):
                raise RunLocked(locked_message(self.run_dir, holder or _read(lock) or {}))
        try:
            self.log.parent.mkdir(parents=True, exist_ok=True)
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            with open(self.log, "ab") as log:
                log.write(f"\n$ {shlex.join(self.command)}\n".encode())  # one a shell reads back
                log.flush()
                self.process = subprocess.Popen(self.command, stdout=log, stderr=subprocess.STDOUT,
                                                stdin=subprocess.DEVNULL, env=env)
            _write_lock(lock, {"pid": self.process.pid, "token": process_token(self.process.pid),
                               "command": self.command})
        except BaseException:
            lock.unlink(missing_ok=True)
            raise
        threading.Thread(target=self._release_on_exit, args=(self.process,), daemon=True).start()

    def _release_on_exit(self, process: subprocess.Popen) -> None:
        process.wait()
        doc = _read(lock_path(self.run_dir))
        if isinstance(doc, dict) and doc.get("pid") == process.pid:
            lock_path(self.run_dir).unlink(missing_ok=True)

    @property
    def running(self) -> bool:
        if self.attached_pid is not None:
            return process_alive(self.attached_pid, self.attached_token)
        return self.process is not None and self.process.poll() is None

    def stop(self) -> None:
        """Ask the trainer to stop after its current step (it writes its checkpoint)."""
        if self.running:
            self.stop_asked = True
            if self.attached_pid is not None:
                os.kill(self.attached_pid, signal.SIGTERM)
            else:
                self.process.send_signal(signal.SIGTERM)

    def kill(self, wait: float = 10.0) -> None:
        """Stop and wait; kill if it does not stop in ``wait`` seconds (server shutdown)."""
        if not self.running:
            return
        self.stop()
        if self.attached_pid is not None:
            t0 = time.monotonic()
            while self.running and time.monotonic() - t0 < wait:
                time.sleep(0.1)
            if self.running:
                os.kill(self.attached_pid, signal.SIGKILL)
            return
        try:
            self.process.wait(wait)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(5)

    def status(self) -> dict:
        """What the page shows: state, step of steps, seconds, time left, losses, the log's tail."""
        progress = read_progress(self.run_dir)
        if self.attached_pid is not None:  # not our child: no return code; the trainer's own file says
            rc = None
            ended = (progress or {}).get("state")
            state = "running" if self.running else ("done" if ended == "done" else
                                                    "stopped" if ended == "stopped" or self.stop_asked else "failed")
        else:
            rc = None if self.process is None else self.process.poll()
            if rc is None:
                state = "running"
            elif rc == 0:
                state = "done"
            elif self.stop_asked:
                state = "stopped"
            else:
                state = "failed"
        doc = {"project": self.project, "state": state, "returncode": rc, "resume": self.resume,
               "progress": progress, "log": log_tail(self.log)}
        if self.attached_pid is not None:
            doc["attached"] = self.attached_pid
        if state == "failed":
            doc["error"] = last_error(self.log)
        return doc


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def read_progress(run_dir: Path) -> dict | None:
    """Where the run is: ``RUN/progress.json`` of the deformation stage, or, once the
    refinement stage has begun, ``RUN/refine/progress.json``; None when there is none (yet)."""
    deform = _read(Path(run_dir) / run_folder.PROGRESS)
    refine = _read(Path(run_dir) / run_folder.REFINE_DIR / run_folder.PROGRESS)
    return refine if refine is not None else deform


def undertrained(run_dir: Path) -> dict | None:
    """``{"step": N, "of": M}`` when the run's deformation stage trained fewer steps N than
    train's default M (:class:`~neuralpuppet.deform.config.TrainConfig`), else None: the
    page's "undertrained: N of M steps" badge."""
    from neuralpuppet.deform.config import TrainConfig

    progress = _read(Path(run_dir) / run_folder.PROGRESS)
    if not progress or not isinstance(progress.get("step"), int):
        return None
    recommended = TrainConfig().steps
    return {"step": progress["step"], "of": recommended} if progress["step"] < recommended else None


def preview_path(run_dir: Path) -> Path:
    """The latest preview of the stage :func:`read_progress` reports."""
    p = read_progress(run_dir)
    if p is not None and p.get("stage") == "refine":
        return Path(run_dir) / run_folder.REFINE_DIR / "preview.png"
    return Path(run_dir) / "preview_latest.png"


def log_tail(path: Path, lines: int = 12) -> list[str]:
    """The last lines of a job's log, progress-bar redraws (carriage returns) collapsed."""
    try:
        data = Path(path).read_bytes()[-20000:].decode("utf-8", "replace")
    except OSError:
        return []
    out = [ln.rsplit("\r", 1)[-1].rstrip() for ln in data.split("\n")]
    return [ln for ln in out if ln][-lines:]


def last_error(path: Path) -> str:
    """The trainer's own error line (``error: ...``), else the log's last line."""
    tail = log_tail(path, 40)
    errors = [ln for ln in tail if ln.startswith("error:")]
    return (errors[-1] if errors else (tail[-1] if tail else "the training process ended without a message"))


class JobRunner:
    """At most one training job; the latest job of each project is kept for its status."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.jobs: dict[str, TrainingJob] = {}

    def active(self) -> TrainingJob | None:
        for job in self.jobs.values():
            if job.running:
                return job
        return None

    def check_free(self) -> None:
        """Raise :class:`JobBusy` (naming the running job and its step) if a job runs."""
        busy = self.active()
        if busy is not None:
            p = busy.status().get("progress") or {}
            where = f", step {p['step']} of {p['steps']}" if p.get("steps") else ""
            if busy.attached_pid is not None:
                where += f", pid {busy.attached_pid}, left running by an earlier server"
            raise JobBusy(f"a training job is already running (project {busy.project!r}{where}): "
                          "one job at a time; stop it first or wait for it to finish")

    def start(self, job: TrainingJob) -> TrainingJob:
        with self.lock:
            self.check_free()
            job.start()
            self.jobs[job.project] = job
            return job

    def attach(self, project: str, run_dir: Path, log: Path) -> TrainingJob | None:
        """Follow the trainer that holds ``run_dir``'s lock, left running by a server that was
        killed; None when no live process holds it (a stale lock is removed)."""
        holder = lock_holder(run_dir)
        if holder is None or not isinstance(holder.get("pid"), int):
            return None
        with self.lock:
            command = holder.get("command")
            job = TrainingJob(project, Path(run_dir), command if isinstance(command, list) else [], Path(log),
                              resume=True, attached_pid=holder["pid"], attached_token=holder.get("token"))
            self.jobs[project] = job
            return job

    def get(self, project: str) -> TrainingJob | None:
        return self.jobs.get(project)

    def shutdown(self) -> None:
        for job in list(self.jobs.values()):
            job.kill()


def _base_command(run_dir: Path, stage: str, refine_steps: int | None, preview_seconds: float) -> list[str]:
    cmd = [sys.executable, "-m", "neuralpuppet", "train", "--out", str(run_dir), "--quiet",
           "--preview-seconds", f"{preview_seconds:g}", "--stage", stage]
    return cmd + (["--refine-steps", str(refine_steps)] if refine_steps is not None else [])


def train_command(frames: str, puppet: Path, run_dir: Path, *, steps: int, size: int, batch_size: int,
                  sheet_grid: str | None = None, search: bool = True, pose_augment: int | None = None,
                  stage: str = "deform", refine_steps: int | None = None,
                  preview_seconds: float = PREVIEW_SECONDS) -> list[str]:
    """The ``neuralpuppet train`` command line of a new job (the same a user would type).

    ``stage`` "all" adds the refinement stage after the deformation stage (``refine_steps``
    generator steps; default train's)."""
    cmd = _base_command(run_dir, stage, refine_steps, preview_seconds)
    cmd += ["--frames", str(frames), "--puppet", str(puppet), "--steps", str(steps), "--size", str(size),
            "--batch-size", str(batch_size)]
    if sheet_grid:
        cmd += ["--sheet-grid", sheet_grid]
    if not search:
        cmd += ["--search-at", "none"]
    if pose_augment is not None:
        cmd += ["--pose-augment", str(pose_augment)]
    return cmd


def resume_command(run_dir: Path, *, stage: str = "deform", refine_steps: int | None = None,
                   preview_seconds: float = PREVIEW_SECONDS) -> list[str]:
    """``neuralpuppet train --resume`` of a stopped run (its saved settings apply)."""
    return _base_command(run_dir, stage, refine_steps, preview_seconds) + ["--resume"]
