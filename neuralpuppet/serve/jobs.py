"""Training as a background job of the server: one ``neuralpuppet train`` process at a time.

The job is a child process, not a thread: it has its own interpreter (no lock shared with the
page's solves), it stops the way a terminal run stops (SIGTERM: it finishes its step, writes
its checkpoint and exits; ``--resume`` continues), and a crash in it cannot take the server
down. The page follows it through the files the trainer writes anyway:
``RUN/progress.json`` (:func:`~neuralpuppet.utils.run_folder.write_progress`, at least every
``--preview-seconds``) and ``RUN/preview_latest.png``; its log (stderr) goes to ``RUN/../train.log``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

from neuralpuppet.errors import InputError
from neuralpuppet.utils import run_folder

#: seconds between live previews of a job started from the page (the page polls every second)
PREVIEW_SECONDS = 2.5


class JobBusy(InputError):
    """A second training job was asked for while one runs."""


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

    def start(self) -> None:
        self.log.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(self.log, "ab") as log:
            log.write(f"\n$ {' '.join(self.command)}\n".encode())
            log.flush()
            self.process = subprocess.Popen(self.command, stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, env=env)

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def stop(self) -> None:
        """Ask the trainer to stop after its current step (it writes its checkpoint)."""
        if self.running:
            self.stop_asked = True
            self.process.send_signal(signal.SIGTERM)

    def kill(self, wait: float = 10.0) -> None:
        """Stop and wait; kill if it does not stop in ``wait`` seconds (server shutdown)."""
        if not self.running:
            return
        self.stop()
        try:
            self.process.wait(wait)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(5)

    def status(self) -> dict:
        """What the page shows: state, step of steps, seconds, time left, losses, the log's tail."""
        progress = read_progress(self.run_dir)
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
            raise JobBusy(f"a training job is already running (project {busy.project!r}{where}): "
                          "one job at a time; stop it first or wait for it to finish")

    def start(self, job: TrainingJob) -> TrainingJob:
        with self.lock:
            self.check_free()
            job.start()
            self.jobs[job.project] = job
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
