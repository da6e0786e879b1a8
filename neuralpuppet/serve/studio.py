"""The studio: from a character's frames to a trained puppet in the browser.

``neuralpuppet serve`` with no run, or with a folder of runs, opens this start screen; a run
opens in the posing page of :mod:`neuralpuppet.serve.app`, mounted under ``/runs/NAME/``.

A *workspace* is a folder of projects (and of runs trained elsewhere). A project is one
character, laid out so that the command line can redo every step::

    WORKSPACE/NAME/project.json       where the frames are, the canvas size, the reference frame
    WORKSPACE/NAME/frames/            uploaded frames (absent when the frames are a local path)
    WORKSPACE/NAME/template/          the painted template, beside the frames:
        reference.png                   the reference frame, full resolution
        masks/00_body.png ...           one amodal mask per part, numbered back to front
        order.txt                       the part names, back to front
        labels.png, labels.json         the visible parts as a label map (front-most wins)
        joints.json                     the joint edits made on the page (puppet build --joints)
        BUILD.txt                       the `neuralpuppet puppet build` command that rebuilds the puppet
    WORKSPACE/NAME/puppet/            the puppet built from the template
    WORKSPACE/NAME/run/               the training run (neuralpuppet train --out)
    WORKSPACE/NAME/train.log          the training job's log
    WORKSPACE/NAME/keypoints.json     named points clicked on frames, in the point-tracks format
                                      of :mod:`neuralpuppet.data.truth` (evaluate --ground-truth)

Painting happens in the page (one canvas per part, so parts may overlap); the server receives
finished masks. Training runs as a child process (:mod:`neuralpuppet.serve.jobs`), one at a
time. Local paths are read only when the server is bound to loopback (``local_paths``);
otherwise frames and templates come in as uploads.
"""

from __future__ import annotations

import base64
import errno
import os
import re
import shutil
import tempfile
import threading
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import FileResponse, RedirectResponse, Response
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from neuralpuppet.data.canvas import _as_rgba
from neuralpuppet.deform.config import TrainConfig
from neuralpuppet.errors import InputError, NeuralPuppetError
from neuralpuppet.refine.config import RefineConfig
from neuralpuppet.serve.app import STATIC_DIR
from neuralpuppet.serve.http import (LOOPBACK_HOSTS, MAX_JSON_BYTES, decode_upload, header_name, install_common,
                                     read_limited)
from neuralpuppet.serve.http import json_response as _json
from neuralpuppet.serve.http import png as _png
from neuralpuppet.serve.http import safe_label as _safe_label
from neuralpuppet.serve.jobs import (JobBusy, JobRunner, TrainingJob, lock_holder, locked_message,
                                     preview_path, read_progress, resume_command, train_command, undertrained)
from neuralpuppet.utils import run_folder
from neuralpuppet.utils.io import atomic_dir, atomic_path, read_json, write_json

PROJECT_FILE = "project.json"
FRAMES_DIR, TEMPLATE_DIR, PUPPET_DIR, RUN_DIR = "frames", "template", "puppet", "run"
KEYPOINTS_FILE, LOG_FILE = "keypoints.json", "train.log"
#: largest frame, video or layered-file upload, bytes
MAX_STUDIO_UPLOAD = 64 * 1024 * 1024
#: largest template (the painted masks, PNG data URLs in JSON), bytes
MAX_TEMPLATE_BYTES = 32 * 1024 * 1024
MAX_PARTS = 32
#: a project name: letters or digits of any script, then also space . _ -
PROJECT_NAME = re.compile(r"^[^\W_][\w .-]{0,59}$")
PROJECT_VERSION = 1
#: training steps timed for the estimate of a job's time (the first, slower, among them)
ESTIMATE_STEPS = 4


# ---------------------------------------------------------------------------------------------
# request bodies
# ---------------------------------------------------------------------------------------------
class NewProject(BaseModel):
    name: str = Field(min_length=1, max_length=60)
    canvas_size: int = Field(128, description="training canvas S (power of two, 32..512)")


class FramesPath(BaseModel):
    path: str = Field(min_length=1, max_length=4096)
    sheet_grid: str | None = Field(None, max_length=40, description="ROWSxCOLS or cell:WxH for a sprite sheet")


class Reference(BaseModel):
    frame: int = Field(ge=0)


class PaintedPart(BaseModel):
    name: str = Field(min_length=1, max_length=60)
    mask: str = Field(description="PNG data URL (or base64) of the part's mask: alpha or brightness >= 50 %")


class Template(BaseModel):
    parts: list[PaintedPart] = Field(min_length=1, max_length=MAX_PARTS, description="back to front")


class JointEditBody(BaseModel):
    parts: tuple[str, str]
    at: tuple[float, float] | None = None
    remove: bool = False


class Build(BaseModel):
    joints: list[JointEditBody] | None = Field(None, description="joint edits (None: keep the saved ones)")
    target_vertices: int | None = Field(None, ge=20, le=20000)


class TemplateImport(BaseModel):
    path: str = Field(min_length=1, max_length=4096)
    order: str | None = Field(None, max_length=4000)


class TrainRequest(BaseModel):
    """A training job's settings; the defaults are train's own (:func:`train_defaults`)."""

    steps: int = Field(TrainConfig.steps, ge=1, le=200000)
    batch_size: int = Field(TrainConfig.batch_size, ge=1, le=256)
    search: bool = True
    pose_augment: int | None = Field(None, ge=0, le=64)
    stage: str = Field("deform", pattern="^(deform|all)$",
                       description="deform: the deformation stage; all: then the refinement stage (generated frames)")
    refine_steps: int | None = Field(None, ge=1, le=100000)
    replace: bool = Field(False, description="start over: the existing run of this project is deleted")


def train_defaults() -> dict:
    """The training page's starting values (``GET /api/studio``: ``train_defaults``), read from
    :class:`~neuralpuppet.deform.config.TrainConfig` and
    :class:`~neuralpuppet.refine.config.RefineConfig`, so a default is written once."""
    deform = TrainConfig()
    return {"steps": deform.steps, "batch_size": deform.batch_size, "search": bool(deform.search_at),
            "pose_augment": deform.pose_augment, "refine_steps": RefineConfig().steps}


class MoreSteps(BaseModel):
    steps: int = Field(ge=1, le=200000, description="deformation steps to add to a finished run")


class Keypoints(BaseModel):
    points: list[str] = Field(max_length=200, description="the point names")
    frames: dict[str, dict[str, list[float]]] = Field(
        default_factory=dict, description="frame name -> point name -> [x, y] (visible) or [x, y, 0] (hidden)")


# ---------------------------------------------------------------------------------------------
# projects
# ---------------------------------------------------------------------------------------------
@dataclass
class Project:
    """One character's folder and its ``project.json``."""

    name: str
    folder: Path
    doc: dict

    @property
    def template(self) -> Path:
        return self.folder / TEMPLATE_DIR

    @property
    def run_dir(self) -> Path:
        return self.folder / RUN_DIR

    @property
    def puppet_dir(self) -> Path:
        return self.folder / PUPPET_DIR

    @property
    def canvas_size(self) -> int:
        return int(self.doc["canvas_size"])

    @property
    def source(self) -> Path | None:
        s = self.doc.get("frames", {}).get("source")
        if s is None:
            return None
        p = Path(s)
        return p if p.is_absolute() else self.folder / p

    def save(self) -> None:
        write_json(self.folder / PROJECT_FILE, self.doc)


def is_run(folder: Path) -> bool:
    return (folder / run_folder.CONFIG).is_file() and (folder / run_folder.CHECKPOINT).is_file()


def _data_url_bytes(text: str, what: str) -> bytes:
    payload = text.split(",", 1)[1] if text.startswith("data:") else text
    try:
        return base64.b64decode(payload, validate=True)
    except ValueError:
        raise InputError(f"{what}: not a base64 PNG") from None


def _mask_png(mask: np.ndarray) -> bytes:
    """(H, W) bool -> PNG of white on transparent (the mask-folder format)."""
    rgba = np.zeros(mask.shape + (4,), np.uint8)
    rgba[mask] = 255
    return _png(rgba)


def _parse_canvas(size: int) -> int:
    """The training canvas, checked by the deformation network's own rule (DeformConfig)."""
    from neuralpuppet.deform.model import DeformConfig

    return DeformConfig(canvas_size=size).canvas_size


class OriginalFrames:
    """A project's frames at their own resolution, decoded one at a time when asked for, not
    kept (300 decoded frames of 1024 x 1024 are 0.8 GB): ``frames[i]`` is (H, W, C) uint8; the
    last one asked for is kept. Sizes are in the FrameSet (``fs.source_sizes``)."""

    def __init__(self, source: Path, sheet_grid, names):
        self.source, self.sheet_grid, self.names = Path(source), sheet_grid, tuple(names)
        self._last: tuple[int, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> np.ndarray:
        from neuralpuppet.data.readers import _iter_folder, _make_source, parse_sheet_grid

        last = self._last
        if last is not None and last[0] == index:
            return last[1]
        name = self.names[index]
        if self.source.is_dir():  # a folder's frame is its file: read it alone
            frames = _iter_folder([self.source / name])
        else:  # a video or sheet: read up to the frame
            frames = _make_source(self.source, parse_sheet_grid(self.sheet_grid))[0]()
        frame = next((f for n, f, _ in frames if n == name), None)
        frames.close()
        if frame is None:
            raise InputError(f"{self.source}: frame {name} is gone (the frames changed while they were read)")
        self._last = (index, frame)
        return frame


class Studio:
    """The workspace, its projects' cached frames, the training jobs and the posing pages."""

    def __init__(self, workspace: Path, tmp: Path, local_paths: bool, device: str = "cpu",
                 allowed_hosts: tuple[str, ...] | None = LOOPBACK_HOSTS):
        self.workspace = Path(workspace)
        self.workspace.mkdir(parents=True, exist_ok=True)
        self.tmp, self.local_paths, self.device, self.allowed_hosts = tmp, local_paths, device, allowed_hosts
        self.jobs = JobRunner()
        self.lock = threading.Lock()
        self._frames: dict[str, tuple[tuple, object, list]] = {}
        self.run_apps: dict[str, tuple[float, FastAPI]] = {}
        self._project_locks: dict[str, threading.Lock] = {}
        self.train_lock = threading.Lock()  # held while a training job is checked for and started
        self.attach_orphans()

    def attach_orphans(self) -> list[str]:
        """Follow the trainers that a server killed while training left running (their runs'
        locks name them), so that the page shows them and can stop them; stale locks go.
        Returns the projects re-attached."""
        found = []
        for lock in sorted(self.workspace.glob(f"*/{RUN_DIR}.lock")):
            name = lock.parent.name
            if PROJECT_NAME.match(name) and self.jobs.attach(name, lock.parent / RUN_DIR, lock.parent / LOG_FILE):
                found.append(name)
        return found

    def project_lock(self, name: str) -> threading.Lock:
        """The lock that serialises the changes of one project's frames."""
        with self.lock:
            return self._project_locks.setdefault(name, threading.Lock())

    # -- projects ------------------------------------------------------------------------------
    def project(self, name: str) -> Project:
        folder = self.workspace / name
        if not PROJECT_NAME.match(name) or not (folder / PROJECT_FILE).is_file():
            raise HTTPException(404, f"no project {name!r} in {self.workspace}")
        doc = read_json(folder / PROJECT_FILE)
        if not isinstance(doc, dict) or doc.get("version") != PROJECT_VERSION or "canvas_size" not in doc:
            raise InputError(f"{folder / PROJECT_FILE}: not a neuralpuppet project file (version {PROJECT_VERSION})")
        return Project(name, folder, doc)

    def create(self, name: str, canvas_size: int) -> Project:
        name = name.strip()
        if not PROJECT_NAME.match(name):
            raise InputError(f"project name {name!r}: use letters, digits, spaces, '.', '_' or '-' "
                             "(at most 60, starting with a letter or digit)")
        folder = self.workspace / name
        taken = HTTPException(409, f"{name!r} already exists in the workspace: open it, or choose another name")
        if folder.exists() and not (folder.is_dir() and not any(folder.iterdir())):
            raise taken
        doc = {"version": PROJECT_VERSION, "canvas_size": _parse_canvas(canvas_size), "frames": {}, "reference": None}
        # built under a temporary name and renamed into place: a creation that fails (a full disk)
        # leaves nothing; an empty folder of the name (left by one before this was so) is taken over
        try:
            if folder.is_dir():
                folder.rmdir()
            with atomic_dir(folder) as tmp:
                Project(name, tmp, doc).save()
        except InputError:  # created meanwhile by another request
            raise taken from None
        except OSError as exc:
            if exc.errno in (errno.EEXIST, errno.ENOTEMPTY):
                raise taken from None
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise HTTPException(507, f"project {name!r} not created: {os.strerror(exc.errno).lower()} "
                                         f"in {self.workspace} (nothing was written)") from None
            raise
        return Project(name, folder, doc)

    def listing(self) -> dict:
        projects, runs = [], []
        for sub in sorted(self.workspace.iterdir()) if self.workspace.is_dir() else []:
            if not sub.is_dir():
                continue
            if (sub / PROJECT_FILE).is_file():
                try:
                    p = self.project(sub.name)
                except (HTTPException, InputError):
                    continue
                projects.append({"name": p.name, "has_frames": p.source is not None,
                                 "has_puppet": (p.puppet_dir / "puppet.json").is_file(),
                                 "has_run": is_run(p.run_dir), "reference": p.doc.get("reference"),
                                 "undertrained": undertrained(p.run_dir) if is_run(p.run_dir) else None})
            elif is_run(sub) or is_run(sub / RUN_DIR):  # a run, or a folder holding one as run/
                runs.append({"name": sub.name, "undertrained": undertrained(sub if is_run(sub) else sub / RUN_DIR)})
        job = self.jobs.active()
        return {"workspace": str(self.workspace), "local_paths": self.local_paths, "projects": projects,
                "runs": runs, "job": None if job is None else job.status(),
                "limits": {"upload_bytes": MAX_STUDIO_UPLOAD, "parts": MAX_PARTS}, "train_defaults": train_defaults()}

    # -- frames --------------------------------------------------------------------------------
    def frameset(self, p: Project):
        """The project's frames as the trainer will load them, and the original frames
        (:class:`OriginalFrames`, decoded on demand); cached.

        Raises:
            HTTPException: 413, more frames or pixels than one source may hold (one line).
        """
        from neuralpuppet.data.frames import load_frames
        from neuralpuppet.data.readers import SourceTooLarge

        src = p.source
        if src is None:
            raise HTTPException(409, "this project has no frames yet: choose a folder, video, GIF or sprite "
                                     "sheet, or upload frames")
        grid = p.doc["frames"].get("sheet_grid")
        key = self._frames_key(p)
        cached = self._frames.get(p.name)
        if cached is not None and cached[0] == key:
            return cached[1], cached[2]
        try:
            fs = load_frames(src, canvas_size=p.canvas_size, sheet_grid=grid)
        except SourceTooLarge as exc:
            raise HTTPException(413, str(exc)) from None
        raw = OriginalFrames(src, grid, fs.names)  # decoded on demand, not kept
        self._frames[p.name] = (key, fs, raw)
        return fs, raw

    @staticmethod
    def _frames_key(p: Project) -> tuple:
        """What the cached frames of ``p`` were read from: the source, grid, canvas and file times."""
        src = p.source

        def mtime(f: Path):
            try:
                return f.stat().st_mtime_ns
            except OSError:  # gone while listed
                return None

        stamp = tuple(sorted((f.name, mtime(f)) for f in src.iterdir() if not f.name.startswith("."))) \
            if src.is_dir() else mtime(src)
        return (str(src), p.doc["frames"].get("sheet_grid"), p.canvas_size, stamp)

    def replace_frames(self, p: Project, staged: Path, staging: Path, grid: str | None) -> None:
        """Make the frames read from ``staged`` (a file or folder in the staging folder
        ``staging``) the project's frames: read and checked first, then the staging folder
        takes the place of ``frames/`` by renames, and the old frames are deleted last.

        Raises:
            InputError: the new frames do not load (the project keeps its frames).
        """
        folder = p.folder / FRAMES_DIR
        final = folder / staged.relative_to(staging)
        trial = Project(p.name, p.folder, {**p.doc, "frames": {"source": str(staged), "sheet_grid": grid}})
        # named as the user sent it, not by the staging folder's path
        shown = str(folder) if staged == staging else staged.name
        try:
            self.frameset(trial)  # the trainer's reader and the raw frames: what frames_doc will read
        except NeuralPuppetError as exc:
            raise InputError(str(exc).replace(str(staged), shown).replace(str(staging), str(folder))) from None
        except HTTPException as exc:  # 413: too many frames
            raise HTTPException(exc.status_code, str(exc.detail).replace(str(staged), shown)
                                .replace(str(staging), str(folder))) from None
        except Exception as exc:  # noqa: BLE001 (a reader's own error: still a 400 that keeps the frames)
            raise InputError(f"{staged.name}: cannot read these frames ({exc.__class__.__name__}: {exc})") from None
        cached = self._frames.get(p.name)
        old = folder.with_name(f".{FRAMES_DIR}-old-{uuid.uuid4().hex[:8]}") if folder.exists() else None
        if old is not None:
            os.replace(folder, old)
        os.replace(staging, folder)
        p.doc["frames"] = {"source": str(final.relative_to(p.folder)), "sheet_grid": grid}
        p.save()
        if cached is not None and cached[0][0] == str(staged):  # the same files, renamed: not read again
            self._frames[p.name] = (self._frames_key(p), cached[1], OriginalFrames(p.source, grid, cached[1].names))
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    def split(self, p: Project, fs) -> list[str]:
        """"train" / "test" per frame, as ``train`` will split them: the run's split
        (:func:`~neuralpuppet.data.split.run_split`) with the training defaults the page starts
        (:class:`~neuralpuppet.deform.config.TrainConfig`), the reference frame training."""
        from neuralpuppet.data.split import run_split

        ref = p.doc.get("reference")
        reference = fs.images[fs.names.index(ref)] if ref in fs.names else None
        if len(fs) < 2:
            return ["train"] * len(fs)
        defaults = TrainConfig()
        s = run_split(fs, reference, seed=defaults.seed, test_frames=defaults.test_frames)
        train = set(np.asarray(s.train).tolist())
        return ["train" if i in train else "test" for i in range(len(fs))]

    def frames_doc(self, p: Project) -> dict:
        fs, _ = self.frameset(p)
        split = self.split(p, fs)
        return {"count": len(fs), "canvas_size": fs.canvas_size, "reference": p.doc.get("reference"),
                "source": str(p.source), "sheet_grid": p.doc["frames"].get("sheet_grid"),
                "frames": [{"index": i, "name": n, "split": split[i], "size": [int(w), int(h)]}
                           for i, (n, (w, h)) in enumerate(zip(fs.names, fs.source_sizes))]}

    # -- template and puppet -------------------------------------------------------------------
    def reference_path(self, p: Project) -> Path:
        path = p.template / "reference.png"
        if not path.is_file():
            raise HTTPException(409, "choose the reference frame first")
        return path

    def build(self, p: Project, target_vertices: int | None = None) -> dict:
        """Build the puppet from the saved template (the command of BUILD.txt) and describe it."""
        import warnings

        from neuralpuppet.puppet.build import BuildSettings, build_puppet, read_joints_file
        from neuralpuppet.puppet.model import save_puppet
        from neuralpuppet.puppet.sources import read_parts

        masks = p.template / "masks"
        if not masks.is_dir() or not any(masks.iterdir()):
            raise HTTPException(409, "paint at least one part first")
        joints_file = p.template / "joints.json"
        settings = BuildSettings(canvas_size=p.canvas_size, target_vertices=target_vertices).validate()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            source = read_parts(masks, self.reference_path(p))
            if self.modal(source):  # no part painted under another: what a label map holds
                source = read_parts(p.template / "labels.png", self.reference_path(p))
            joints = read_joints_file(joints_file) if joints_file.is_file() else None
            puppet = build_puppet(source, settings, joints)
        with atomic_dir(p.puppet_dir, force=True) as tmp:
            save_puppet(puppet, tmp)
        self._write_build_txt(p, target_vertices, "labels.png" if source.modal else "masks")
        # the build's own warnings, kept so that a reopened project shows them again
        p.doc["build"] = {"warnings": sorted({page_words(str(w.message), p) for w in caught}),
                          "target_vertices": target_vertices}
        p.save()
        return self.puppet_doc(p, puppet)

    def puppet_doc(self, p: Project, puppet=None) -> dict:
        """What the page shows of the built puppet (``puppet`` or the saved one): its description,
        the build's warnings, the mesh and the joint edits."""
        from neuralpuppet.puppet.info import describe
        from neuralpuppet.puppet.model import load_puppet

        if puppet is None:
            if not (p.puppet_dir / "puppet.json").is_file():
                raise HTTPException(404, "no puppet built yet")
            puppet = load_puppet(p.puppet_dir)
        info = describe(puppet)
        built = p.doc.get("build") or {}
        info["warnings"] = sorted(set(built.get("warnings", [])) | {page_words(w, p) for w in info.get("warnings", [])})
        stale = self.run_puppet_note(p)
        if stale:
            info["warnings"].append(stale)
        joints_file = p.template / "joints.json"
        return {"info": info, "mesh": {"vertices": np.round(puppet.vertices, 2).tolist(),
                                       "faces": np.asarray(puppet.faces).tolist(),
                                       "vertex_part": np.asarray(puppet.vertex_part).tolist()},
                "joints_file": read_json(joints_file) if joints_file.is_file() else None,
                "target_vertices": built.get("target_vertices")}

    def run_puppet_note(self, p: Project) -> str | None:
        """A note when the project's trained run holds another puppet than the built one (it was
        rebuilt after training): the run and its posing page keep the one they were trained on."""
        from neuralpuppet.puppet.model import load_puppet

        run_puppet = p.run_dir / run_folder.PUPPET_DIR
        if not is_run(p.run_dir) or not (run_puppet / "puppet.json").is_file():
            return None
        if read_json(run_puppet / "puppet.json") == read_json(p.puppet_dir / "puppet.json"):
            return None
        old = load_puppet(run_puppet)
        return (f"The trained run keeps the puppet it was trained on ({len(old.part_names)} parts: "
                f"{', '.join(old.part_names)}), and so does its posing page: Start over in step 3 to train this one.")

    @staticmethod
    def modal(source) -> bool:
        """True when no two parts overlap: the template is then a label map (an imported one, or
        parts painted edge to edge), and is built as one, so that the builder grows each part
        a little under the parts in front of it (the hinge overlaps) and joins a part that
        those parts cut in pieces, as ``puppet build`` does with a label map."""
        if len(source.parts) < 2:
            return False
        count = sum(layer.mask.astype(np.uint8) for layer in source.parts)
        return int(count.max()) <= 1

    def _write_build_txt(self, p: Project, target_vertices: int | None, parts: str = "masks") -> None:
        t = p.template
        cmd = (f'neuralpuppet puppet build --image "{t / "reference.png"}" --parts "{t / parts}" '
               f'--canvas-size {p.canvas_size} --out "{p.puppet_dir}" --force')
        if (t / "joints.json").is_file():
            cmd += f' --joints "{t / "joints.json"}"'
        if target_vertices:
            cmd += f" --target-vertices {target_vertices}"
        with atomic_path(t / "BUILD.txt") as tmp:
            tmp.write_text("# rebuilds the puppet the page built from this template\n" + cmd + "\n")

    # -- posing pages --------------------------------------------------------------------------
    def run_dir(self, name: str) -> Path:
        """A run of the workspace by name: WORKSPACE/NAME (a run) or a project's WORKSPACE/NAME/run."""
        if not PROJECT_NAME.match(name):
            raise HTTPException(404, f"no run {name!r}")
        for d in (self.workspace / name, self.workspace / name / RUN_DIR):
            if is_run(d):
                return d
        raise HTTPException(404, f"no trained run {name!r} in {self.workspace} (train it first)")

    def run_app(self, name: str) -> FastAPI:
        """The posing page of a run, made once and again when its checkpoint changes."""
        from neuralpuppet.serve.app import create_app

        d = self.run_dir(name)
        job = self.jobs.get(name)
        if job is not None and job.running:
            raise HTTPException(409, f"{name!r} is still training: open it when the job is done or stopped")
        stamp = (d / run_folder.CHECKPOINT).stat().st_mtime
        with self.lock:
            have = self.run_apps.get(name)
            if have is None or have[0] != stamp:
                sub = self.tmp / f"run-{len(self.run_apps)}-{abs(hash(name)) % 10**6}"
                app = create_app(d, device=self.device, tmp_dir=sub, allowed_hosts=self.allowed_hosts, title=name)
                self.run_apps[name] = have = (stamp, app)
            return have[1]


class RunPages:
    """ASGI app mounted at ``/runs/{name}``: hands each request to that run's posing page."""

    def __init__(self, studio: Studio):
        self.studio = studio

    async def __call__(self, scope, receive, send):
        from starlette.concurrency import run_in_threadpool

        from neuralpuppet.serve.http import error as _error

        name = scope.get("path_params", {}).get("name", "")
        if scope["type"] == "http" and scope["path"] == scope.get("root_path", ""):
            return await RedirectResponse(scope["path"] + "/")(scope, receive, send)
        try:
            app = await run_in_threadpool(self.studio.run_app, name)
        except HTTPException as exc:
            return await _error(exc.status_code, exc.detail)(scope, receive, send)
        except InputError as exc:
            return await _error(400, str(exc))(scope, receive, send)
        await app(scope, receive, send)


# ---------------------------------------------------------------------------------------------
# the application
# ---------------------------------------------------------------------------------------------
def create_studio(workspace, device: str = "cpu", tmp_dir=None, local_paths: bool = True,
                  allowed_hosts: tuple[str, ...] | None = LOOPBACK_HOSTS) -> FastAPI:
    """The FastAPI application of the start screen over ``workspace``.

    Args:
        workspace: folder of projects and runs (created if missing).
        local_paths: read frames and templates from paths on this machine (only when bound to
            loopback: a page on another machine must not read this one's files).
        allowed_hosts: as for :func:`~neuralpuppet.serve.app.create_app`.
    """
    from contextlib import asynccontextmanager

    from starlette.routing import Mount

    own_tmp = tmp_dir is None
    tmp = Path(tempfile.mkdtemp(prefix="neuralpuppet-studio-")) if own_tmp else Path(tmp_dir)
    tmp.mkdir(parents=True, exist_ok=True)
    st = Studio(Path(workspace), tmp, local_paths, device, allowed_hosts)

    @asynccontextmanager
    async def lifespan(_app):
        yield
        st.jobs.shutdown()
        if own_tmp:
            shutil.rmtree(tmp, ignore_errors=True)

    app = FastAPI(title="neuralpuppet studio", docs_url=None, redoc_url=None, openapi_url=None, lifespan=lifespan)
    app.state.studio = st
    install_common(app, allowed_hosts, _body_limit)
    app.router.routes.append(Mount("/runs/{name}", app=RunPages(st)))

    _page_routes(app)
    _project_routes(app, st)
    _frame_upload_routes(app, st)
    _frame_routes(app, st)
    _template_routes(app, st)
    _template_import_routes(app, st)
    _build_routes(app, st)
    _train_routes(app, st)
    _train_control_routes(app, st)
    _keypoint_routes(app, st)
    return app


def _body_limit(path: str) -> int:
    """The largest request body for ``path``, bytes."""
    if path.startswith("/runs/"):
        return MAX_STUDIO_UPLOAD  # the posing page checks its own limits
    if path.endswith("/upload"):
        return MAX_STUDIO_UPLOAD
    if path.endswith("/template"):
        return MAX_TEMPLATE_BYTES
    return MAX_JSON_BYTES


def _need_local(st: Studio) -> None:
    """403 unless this server may read paths of its machine."""
    if not st.local_paths:
        raise HTTPException(403, "this server reads no paths of its machine (it is not bound to loopback): "
                                 "upload the files instead")


def _page_routes(app: FastAPI) -> None:
    """The start screen's page and its static files."""
    from fastapi.staticfiles import StaticFiles

    @app.get("/", include_in_schema=False)
    def index():
        return FileResponse(STATIC_DIR / "studio.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")


def _project_routes(app: FastAPI, st: Studio) -> None:
    """The workspace's listing and its projects: create, open, delete."""

    @app.get("/api/studio")
    def studio_info():
        return st.listing()

    @app.post("/api/projects")
    def new_project(body: NewProject):
        p = st.create(body.name, body.canvas_size)
        return {"name": p.name}

    @app.delete("/api/projects/{name}")
    def delete_project(name: str):
        """Delete a project's folder (its uploaded frames, template, puppet, run); frames read
        from elsewhere on this machine stay where they are. Refused while it trains."""
        with st.train_lock, st.project_lock(name):
            p = st.project(name)
            job = st.jobs.get(p.name)
            if (job is not None and job.running) or lock_holder(p.run_dir) is not None:
                raise HTTPException(409, f"{p.name} is training: stop its job first, then delete it")
            trash = p.folder.with_name(f".{p.name}-deleted-{uuid.uuid4().hex[:8]}")
            os.replace(p.folder, trash)  # gone from the listing at once; then deleted
            st._frames.pop(p.name, None)
            st.run_apps.pop(p.name, None)
            shutil.rmtree(trash, ignore_errors=True)
            return {"deleted": p.name}

    @app.get("/api/projects/{name}")
    def get_project(name: str):
        p = st.project(name)
        out = {"name": p.name, "folder": str(p.folder), "canvas_size": p.canvas_size, "reference": p.doc.get("reference"),
               "frames": None, "template": None, "has_puppet": (p.puppet_dir / "puppet.json").is_file(),
               "has_run": is_run(p.run_dir), "train": _train_status(st, p), "train_settings": p.doc.get("train")}
        if p.source is not None:
            out["frames"] = st.frames_doc(p)
        masks = p.template / "masks"
        if masks.is_dir():
            out["template"] = {"parts": [f.stem.split("_", 1)[1] for f in sorted(masks.glob("*.png"))]}
        return out


def _store_frames(st: Studio, name: str, kind: str, data: bytes, label: str, sheet_grid: str | None,
                  if_new: bool) -> dict:
    """An uploaded file into project ``name``'s frames, as :func:`_frame_upload_routes`' upload says."""
    from neuralpuppet.data.frames import VIDEO_SUFFIXES, parse_sheet_grid

    if kind == "video":
        suffix = Path(label).suffix.lower()
        if suffix not in VIDEO_SUFFIXES:
            raise HTTPException(415, f"{label}: not a video or GIF (accepted: {', '.join(VIDEO_SUFFIXES)})")
        if not data:
            raise HTTPException(400, "empty upload")
        content, grid = data, None
    else:
        suffix = ".png"
        content = _png(decode_upload(data))  # a non-image: 415 with a clear message
        grid = None
        if kind == "sheet":
            parse_sheet_grid(sheet_grid)
            grid = sheet_grid
    # one change of a project's frames at a time: parallel uploads each get their own name
    with st.project_lock(name):
        q = st.project(name)  # as the upload before this one left it
        folder = q.folder / FRAMES_DIR
        staging = Path(tempfile.mkdtemp(prefix=f".{FRAMES_DIR}-new-", dir=q.folder))
        try:
            if kind == "image" and q.source is not None and q.source == folder and folder.is_dir():
                same = _same_file(folder, content) if if_new else None
                if same is not None:
                    raise HTTPException(409, f"{label} is already in the project as {same}: not added again")
                # one more frame: in place under a new name, taken back if the frames no longer load
                dest = _fresh(folder, Path(label).stem, suffix)
                (staging / dest.name).write_bytes(content)
                os.replace(staging / dest.name, dest)
                try:
                    doc = st.frames_doc(q)
                except BaseException:
                    dest.unlink(missing_ok=True)
                    raise
                q.save()
                return {"saved": dest.name, **doc}
            # new frames: written and read in the staging folder, then swapped in
            dest = _fresh(staging, Path(label).stem, suffix)
            dest.write_bytes(content)
            st.replace_frames(q, dest if kind != "image" else staging, staging, grid)
            if kind != "image":
                q.doc["reference"] = None
                q.save()
            return {"saved": dest.name, **st.frames_doc(q)}
        finally:
            shutil.rmtree(staging, ignore_errors=True)


def _frame_upload_routes(app: FastAPI, st: Studio) -> None:
    """A project's frames in: a path on this machine, or an uploaded file."""

    @app.post("/api/projects/{name}/frames/path")
    def frames_from_path(name: str, body: FramesPath):
        from neuralpuppet.data.frames import parse_sheet_grid

        _need_local(st)
        st.project(name)
        src = Path(body.path).expanduser()
        if not src.exists():
            raise InputError(f"{src}: no such file or folder on this machine")
        parse_sheet_grid(body.sheet_grid)  # a bad grid: one line now, not at training
        with st.project_lock(name):
            p = st.project(name)
            old = dict(p.doc["frames"])
            p.doc["frames"] = {"source": str(src.resolve()), "sheet_grid": body.sheet_grid}
            try:
                doc = st.frames_doc(p)
            except BaseException:
                p.doc["frames"] = old
                raise
            p.doc["reference"] = None
            p.save()
            return doc

    @app.post("/api/projects/{name}/frames/upload")
    async def frames_upload(name: str, request: Request, kind: str = "image", sheet_grid: str | None = None,
                            if_new: bool = False):
        """One file as the body: kind=image adds a frame to the project's frames folder (with
        if_new, as the page sends it, a frame already there is refused, 409, not added again);
        kind=video (or GIF) and kind=sheet (with sheet_grid) make the file the project's frames."""
        st.project(name)  # 404 before the body is read
        if kind not in ("image", "video", "sheet"):
            raise HTTPException(422, f"kind must be image, video or sheet, got {kind!r}")
        data = await read_limited(request, MAX_STUDIO_UPLOAD)
        label = _safe_label(header_name(request.headers.get("x-filename")))

        return await run_in_threadpool(_store_frames, st, name, kind, data, label, sheet_grid, if_new)


def _frame_routes(app: FastAPI, st: Studio) -> None:
    """A project's frames: listed, shown, removed; the reference frame chosen."""

    @app.delete("/api/projects/{name}/frames/{index}")
    def remove_frame(name: str, index: int):
        """Remove an uploaded frame (not the reference, not the last one) from the frames folder."""
        with st.project_lock(name):
            p = st.project(name)
            fs, _ = st.frameset(p)
            if not 0 <= index < len(fs):
                raise HTTPException(404, f"no frame {index}: the project has {len(fs)}")
            frame = fs.names[index]
            if p.source != p.folder / FRAMES_DIR or not (p.source / frame).is_file():
                raise HTTPException(409, f"the frames are read from {p.source}: remove {frame} there, then load them again")
            if frame == p.doc.get("reference"):
                raise HTTPException(409, f"{frame} is the reference frame: choose another reference first")
            if len(fs) == 1:
                raise HTTPException(409, f"{frame} is the project's only frame: add others first")
            (p.source / frame).unlink()
            return st.frames_doc(p)

    @app.get("/api/projects/{name}/frames")
    def frames_info(name: str):
        return st.frames_doc(st.project(name))

    @app.get("/api/projects/{name}/frames/sheet.png")
    def frames_sheet(name: str):
        """The contact sheet of the frames on the training canvas, each labelled with its split."""
        from neuralpuppet.utils.images import contact_sheet

        p = st.project(name)
        fs, _ = st.frameset(p)
        split = st.split(p, fs)
        ref = p.doc.get("reference")
        labels = [f"{i} {'REF' if n == ref else split[i]}" for i, n in enumerate(fs.names)]
        return Response(_png(contact_sheet(list(fs.images), labels=labels)), media_type="image/png")

    @app.get("/api/projects/{name}/frames/{index}.png")
    def frame_png(name: str, index: int, canvas: bool = False):
        """A frame: at its own resolution (default, RGBA) or as the trainer sees it (canvas=1)."""
        p = st.project(name)
        fs, raw = st.frameset(p)
        if not 0 <= index < len(fs):
            raise HTTPException(404, f"no frame {index}: the project has {len(fs)}")
        img = fs.images[index] if canvas else raw[index]
        return Response(_png(img), media_type="image/png")

    @app.post("/api/projects/{name}/reference")
    def set_reference(name: str, body: Reference):
        p = st.project(name)
        fs, raw = st.frameset(p)
        if body.frame >= len(fs):
            raise HTTPException(404, f"no frame {body.frame}: the project has {len(fs)}")
        if p.doc.get("reference") not in (None, fs.names[body.frame]) and (p.template / "masks").is_dir():
            shutil.rmtree(p.template / "masks")  # masks of another frame do not fit this one
        p.template.mkdir(parents=True, exist_ok=True)
        with atomic_path(p.template / "reference.png") as t:
            t.write_bytes(_png(_as_rgba(raw[body.frame])))
        p.doc["reference"] = fs.names[body.frame]
        p.save()
        return st.frames_doc(p)


def _template_routes(app: FastAPI, st: Studio) -> None:
    """The painted template: saved as masks, each shown again."""

    @app.post("/api/projects/{name}/template")
    def save_template(name: str, body: Template):
        """The painted parts, back to front: saved as the mask folder ``template/masks``."""
        from neuralpuppet.puppet.sources import _mask_from_image
        from neuralpuppet.utils.io import read_image

        p = st.project(name)
        ref = read_image(st.reference_path(p), "RGBA")
        H, W = ref.shape[:2]
        names = [q.name.strip() for q in body.parts]
        if len(set(names)) != len(names):
            raise InputError("two parts have the same name: part names must be unique")
        masks = []
        for q, n in zip(body.parts, names):
            if not PROJECT_NAME.match(n):
                raise InputError(f"part name {n!r}: use letters, digits, spaces, '.', '_' or '-'")
            arr = decode_upload(_data_url_bytes(q.mask, f"part {n}"))
            if arr.shape[:2] != (H, W):
                raise InputError(f"part {n}: mask of {arr.shape[1]} x {arr.shape[0]} px, the reference is {W} x {H}")
            m = _mask_from_image(_as_rgba(arr))
            if not m.any():
                raise InputError(f"part {n}: nothing painted (an empty mask)")
            masks.append(m)
        with atomic_dir(p.template / "masks", force=True) as tmpdir:
            for k, (n, m) in enumerate(zip(names, masks)):
                (tmpdir / f"{k:02d}_{n}.png").write_bytes(_mask_png(m))
        _write_label_map(p.template, names, masks)
        return {"parts": names, "saved": str(p.template / "masks")}

    @app.get("/api/projects/{name}/template/masks/{index}.png")
    def template_mask(name: str, index: int):
        """The saved mask of the part ``index`` (back to front), white on transparent."""
        p = st.project(name)
        files = sorted((p.template / "masks").glob("*.png")) if (p.template / "masks").is_dir() else []
        if not 0 <= index < len(files):
            raise HTTPException(404, f"no saved mask {index}")
        return Response(files[index].read_bytes(), media_type="image/png", headers={"Cache-Control": "no-store"})


def _import_parts(st: Studio, p: Project, path: Path, order: str | None) -> dict:
    """The parts of a label map, mask folder, PSD or ORA at ``path``, as masks to paint on."""
    from neuralpuppet.puppet.sources import parse_order, read_parts

    # the reference frame is given, so read_parts checks the sizes against it
    try:
        src = read_parts(path, st.reference_path(p), parse_order(order))
    except InputError as exc:  # the page's words: its order field, not the command's flag
        raise InputError(str(exc).replace("pass --order", "type in the order field").replace(
            "--order ", "the order field: ")) from None
    return {"parts": [{"name": layer.name, "mask": "data:image/png;base64," +
                       base64.b64encode(_mask_png(layer.mask)).decode()} for layer in src.parts]}


def _template_import_routes(app: FastAPI, st: Studio) -> None:
    """A template read from a layered file: a path on this machine, or an upload."""

    @app.post("/api/projects/{name}/template/import")
    def import_template(name: str, body: TemplateImport):
        """A label map, a mask folder, a PSD or an ORA on this machine, as masks to paint on."""
        _need_local(st)
        p = st.project(name)
        return _import_parts(st, p, Path(body.path).expanduser(), body.order)

    @app.post("/api/projects/{name}/template/upload")
    async def upload_template(name: str, request: Request, order: str | None = None):
        p = st.project(name)
        data = await read_limited(request, MAX_STUDIO_UPLOAD)
        if not data:
            raise HTTPException(400, "empty upload")
        suffix = ".psd" if data[:4] == b"8BPS" else ".ora" if data[:2] == b"PK" else ".png"
        sent = header_name(request.headers.get("x-filename"))
        label = _safe_label(sent) if sent else f"the uploaded {suffix[1:].upper()} file"

        def work():
            work_dir = Path(tempfile.mkdtemp(dir=st.tmp))
            try:
                path = work_dir / f"parts{suffix}"
                if suffix == ".png" and data[:8] == b"\x89PNG\r\n\x1a\n":
                    decode_upload(data)  # checked as an image; kept as sent (a grey label map stays one)
                    path.write_bytes(data)
                elif suffix == ".png":
                    path.write_bytes(_png(decode_upload(data)))
                else:
                    path.write_bytes(data)
                try:
                    return _import_parts(st, p, path, order)
                except InputError as exc:  # named as the user's file, not the server's temporary one
                    raise InputError(str(exc).replace(str(path), label)) from None
            finally:
                shutil.rmtree(work_dir, ignore_errors=True)

        return await run_in_threadpool(work)


def _build_routes(app: FastAPI, st: Studio) -> None:
    """The puppet: built from the template, shown."""

    @app.post("/api/projects/{name}/puppet")
    def build(name: str, body: Build):
        """Build the puppet from the saved template; ``joints`` replaces template/joints.json."""
        p = st.project(name)
        if body.joints is not None:
            edits = []
            for e in body.joints:
                if e.remove:
                    edits.append({"parts": list(e.parts), "remove": True})
                elif e.at is not None:
                    edits.append({"parts": list(e.parts), "at": [float(e.at[0]), float(e.at[1])]})
                else:
                    raise InputError(f"joint {e.parts[0]}-{e.parts[1]}: give 'at' or 'remove'")
            if edits:
                write_json(p.template / "joints.json", {"auto": True, "joints": edits})
            else:
                (p.template / "joints.json").unlink(missing_ok=True)
        return _json(st.build(p, body.target_vertices))

    @app.get("/api/projects/{name}/puppet")
    def get_puppet(name: str):
        """The saved puppet as the build answered it (a reopened project shows it)."""
        return _json(st.puppet_doc(st.project(name)))

    @app.get("/api/projects/{name}/puppet/preview.png")
    def puppet_preview(name: str):
        from neuralpuppet.puppet.model import load_puppet
        from neuralpuppet.puppet.show import preview

        p = st.project(name)
        return Response(_png(preview(load_puppet(p.puppet_dir))), media_type="image/png")


def _train_status(st: Studio, p: Project) -> dict:
    job = st.jobs.get(p.name)
    if job is not None:
        return job.status()
    progress = read_progress(p.run_dir)
    state = "none" if progress is None and not is_run(p.run_dir) else (
        "done" if progress and progress.get("state") == "done" else "stopped")
    return {"project": p.name, "state": state, "progress": progress, "log": []}

def _start_job(st: Studio, job: TrainingJob) -> dict:
    try:
        return st.jobs.start(job).status()
    except JobBusy as exc:
        raise HTTPException(409, str(exc)) from None


def _start_training(st: Studio, name: str, body: TrainRequest):
    p = st.project(name)
    if not (p.puppet_dir / "puppet.json").is_file():
        raise HTTPException(409, "build the puppet first")
    st.frameset(p)  # frames that do not load: one line now, not in the job's log
    try:
        st.jobs.check_free()  # before anything is deleted
    except JobBusy as exc:
        raise HTTPException(409, str(exc)) from None
    holder = lock_holder(p.run_dir)  # a trainer this server did not start writes the run
    if holder is not None:
        raise HTTPException(409, locked_message(p.run_dir, holder))
    if p.run_dir.exists():
        if not body.replace:
            raise HTTPException(409, f"{p.name} already has a run: resume it, or start over (replace)")
        shutil.rmtree(p.run_dir)
    cmd = train_command(str(p.source), p.puppet_dir, p.run_dir, steps=body.steps, size=p.canvas_size,
                        batch_size=body.batch_size, sheet_grid=p.doc["frames"].get("sheet_grid"),
                        search=body.search, pose_augment=body.pose_augment, stage=body.stage,
                        refine_steps=body.refine_steps if body.stage == "all" else None)
    # the settings the job runs with: the page shows them again (a reload, Start over) and resume reads them
    p.doc["train"] = {"steps": body.steps, "batch_size": body.batch_size, "search": body.search,
                      "pose_augment": body.pose_augment, "stage": body.stage,
                      "refine_steps": body.refine_steps if body.stage == "all" else None}
    p.save()
    return _start_job(st, TrainingJob(p.name, p.run_dir, cmd, p.folder / LOG_FILE))


def _measure_steps(st: Studio, p: Project, body: TrainRequest, steps: int = ESTIMATE_STEPS) -> dict:
    import subprocess
    import time

    out = Path(tempfile.mkdtemp(prefix="estimate-", dir=st.tmp)) / RUN_DIR
    cmd = train_command(str(p.source), p.puppet_dir, out, steps=steps, size=p.canvas_size,
                        batch_size=body.batch_size, sheet_grid=p.doc["frames"].get("sheet_grid"), search=False,
                        pose_augment=body.pose_augment, preview_seconds=1e6)
    try:
        t0 = time.monotonic()
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL)
        wall = time.monotonic() - t0
        progress = read_progress(out)
        if done.returncode != 0 or not progress or not progress.get("step"):
            last = (done.stderr or done.stdout or "").strip().splitlines()[-1:] or ["no output"]
            raise HTTPException(500, f"the timed steps failed: {last[0]}")
    finally:
        shutil.rmtree(out.parent, ignore_errors=True)
    per_step = progress["seconds"] / progress["step"]
    start = max(0.0, wall - progress["seconds"])
    return {"measured_steps": int(progress["step"]), "seconds_per_step": round(per_step, 4),
            "start_seconds": round(start, 1), "steps": body.steps, "batch_size": body.batch_size,
            "canvas_size": p.canvas_size, "search": body.search,
            "estimate_seconds": round(start + per_step * body.steps, 1)}


def _resume_training(st: Studio, name: str):
    p = st.project(name)
    try:
        st.jobs.check_free()  # a job running (or one left running by a killed server) comes first
    except JobBusy as exc:
        raise HTTPException(409, str(exc)) from None
    holder = lock_holder(p.run_dir)
    if holder is not None:
        raise HTTPException(409, locked_message(p.run_dir, holder))
    if not is_run(p.run_dir):
        raise HTTPException(409, "no stopped run to resume: start training first")
    asked = p.doc.get("train", {})
    cmd = resume_command(p.run_dir, stage=asked.get("stage", "deform"), refine_steps=asked.get("refine_steps"))
    return _start_job(st, TrainingJob(p.name, p.run_dir, cmd, p.folder / LOG_FILE, resume=True))


def _train_routes(app: FastAPI, st: Studio) -> None:
    """A training job started, or its time estimated."""

    @app.post("/api/projects/{name}/train")
    def start_training(name: str, body: TrainRequest):
        # one start at a time: the checks, the deletion of a replaced run and the start, so that
        # concurrent requests never delete a run that another one has just started (409, not 500)
        with st.train_lock:
            return _start_training(st, name, body)

    @app.post("/api/projects/{name}/train/estimate")
    def estimate_training(name: str, body: TrainRequest):
        """How long ``body`` would train on this machine, measured: a few deformation steps of
        the same canvas, batch and frames, timed in a trainer of their own (nothing is kept)."""
        with st.train_lock:  # not beside a job (it would slow both, and the figure would be wrong)
            p = st.project(name)
            if not (p.puppet_dir / "puppet.json").is_file():
                raise HTTPException(409, "build the puppet first")
            try:
                st.jobs.check_free()
            except JobBusy as exc:
                raise HTTPException(409, f"{exc}: estimate when no job runs") from None
            return _measure_steps(st, p, body)


def _train_control_routes(app: FastAPI, st: Studio) -> None:
    """A run resumed, trained further, stopped, followed."""

    @app.post("/api/projects/{name}/train/resume")
    def resume_training(name: str):
        with st.train_lock:
            return _resume_training(st, name)

    @app.post("/api/projects/{name}/train/more")
    def train_more(name: str, body: MoreSteps):
        """A finished run trains ``steps`` more deformation steps (``train --resume --steps``:
        its own settings, a later end)."""
        with st.train_lock:
            p = st.project(name)
            try:
                st.jobs.check_free()
            except JobBusy as exc:
                raise HTTPException(409, str(exc)) from None
            holder = lock_holder(p.run_dir)
            if holder is not None:
                raise HTTPException(409, locked_message(p.run_dir, holder))
            progress = read_progress(p.run_dir)
            if not is_run(p.run_dir) or not progress or progress.get("state") != "done":
                raise HTTPException(409, "no finished run to train further: start training, or resume a stopped run")
            if (p.run_dir / run_folder.REFINE_DIR).exists():
                raise HTTPException(409, "this run has a refinement stage, trained on its deformation stage as it is: "
                                         "Start over to train longer")
            total = int(progress["step"]) + body.steps
            cmd = resume_command(p.run_dir, stage="deform") + ["--steps", str(total)]
            if isinstance(p.doc.get("train"), dict):
                p.doc["train"]["steps"] = total
                p.save()
            return _start_job(st, TrainingJob(p.name, p.run_dir, cmd, p.folder / LOG_FILE, resume=True))

    @app.post("/api/projects/{name}/train/stop")
    def stop_training(name: str):
        p = st.project(name)
        job = st.jobs.get(p.name)
        if job is None or not job.running:
            raise HTTPException(409, "no training job of this project is running")
        job.stop()
        return job.status()

    @app.get("/api/projects/{name}/train")
    def get_training(name: str):
        return _train_status(st, st.project(name))

    @app.get("/api/projects/{name}/train/preview.png")
    def training_preview(name: str):
        p = st.project(name)
        path = preview_path(p.run_dir)
        if not path.is_file():
            raise HTTPException(404, "no preview yet")
        return Response(path.read_bytes(), media_type="image/png", headers={"Cache-Control": "no-store"})


def _keypoint_routes(app: FastAPI, st: Studio) -> None:
    """Named points clicked on frames (point-tracks format)."""

    @app.get("/api/projects/{name}/keypoints")
    def get_keypoints(name: str):
        p = st.project(name)
        path = p.folder / KEYPOINTS_FILE
        if not path.is_file():
            return {"points": [], "frames": {}}
        return read_json(path)

    @app.put("/api/projects/{name}/keypoints")
    def put_keypoints(name: str, body: Keypoints):
        """Saved in the point-tracks format (checked by the same reader ``evaluate`` uses)."""
        from neuralpuppet.data.truth import PointTracks, load_truth

        p = st.project(name)
        fs, _ = st.frameset(p)
        names = [n.strip() for n in body.points]
        if len(set(names)) != len(names) or any(not n for n in names):
            raise InputError("point names must be unique and not empty")
        sizes = {Path(n).name: (int(w), int(h)) for n, (w, h) in zip(fs.names, fs.source_sizes)}
        order = {n: i for i, n in enumerate(fs.names)}
        frames = sorted(body.frames, key=lambda f: order.get(f, len(order)))
        xy = np.full((len(frames), len(names), 2), np.nan)
        vis = np.zeros((len(frames), len(names)), bool)
        for i, f in enumerate(frames):
            if Path(f).name not in sizes:
                raise InputError(f"keypoints: no frame {f!r} in this project")
            W, H = sizes[Path(f).name]
            for pt, v in body.frames[f].items():
                if pt not in names:
                    raise InputError(f"keypoints: frame {f}: point {pt!r} is not in the list of points")
                if len(v) not in (2, 3) or not all(np.isfinite(v)):
                    raise InputError(f"keypoints: frame {f}: point {pt}: expected [x, y] or [x, y, 0]")
                if not (0 <= v[0] <= W and 0 <= v[1] <= H):
                    raise InputError(f"keypoints: frame {f}: point {pt} at ({v[0]:g}, {v[1]:g}) is outside "
                                     f"the {W} x {H} frame")
                j = names.index(pt)
                xy[i, j] = v[:2]
                vis[i, j] = len(v) == 2 or v[2] != 0
        tracks = PointTracks(tuple(names), tuple(frames), xy, vis, (None,) * len(names), source="studio")
        path = write_json(p.folder / KEYPOINTS_FILE, tracks.to_json())
        load_truth(path)  # what evaluate will read: fails here, not there
        return {"saved": str(path), "points": len(names), "frames": len(frames)}

    return app


#: the command line's words in build notes -> the page's
_PAGE_WORDS = (("(try a smaller --edge-length)", "(try more vertices: a larger 'vertices about')"),
               ("after the joints file", "after your joint edits"))


def page_words(message: str, p: Project) -> str:
    """A build note in the page's words: without the template file it came from (the page shows
    the parts by name) and without command-line flags."""
    template = str(p.template)
    if message.startswith(template) and ": " in message:
        message = message.split(": ", 1)[1]
    for cli, page in _PAGE_WORDS:
        message = message.replace(cli, page)
    return message[:1].upper() + message[1:]


def _write_label_map(template: Path, names: list[str], masks: list[np.ndarray]) -> None:
    """``order.txt`` (back to front) and the visible parts as a label map, ``labels.png`` (label
    k + 1 = the k-th part, 0 background, the front-most part where parts overlap) with its
    sidecar ``labels.json``. The puppet is built from it when no two parts overlap
    (:meth:`Studio.modal`), else from the amodal masks, since a label map cannot hold what lies
    under another part; ``BUILD.txt`` names the one used."""
    labels = np.zeros(masks[0].shape, np.uint8 if len(masks) < 255 else np.uint16)
    for k, m in enumerate(masks):  # back to front: the front-most wins
        labels[m] = k + 1
    with atomic_path(template / "labels.png") as t:
        t.write_bytes(_png(labels))
    write_json(template / "labels.json", {"parts": [{"name": n, "label": k + 1} for k, n in enumerate(names)]})
    with atomic_path(template / "order.txt") as t:
        t.write_text("\n".join(names) + "\n")


def _same_file(folder: Path, content: bytes) -> str | None:
    """The name of a file in ``folder`` with exactly these bytes (a frame uploaded again), else None."""
    for f in sorted(folder.iterdir()):
        try:
            if f.is_file() and f.stat().st_size == len(content) and f.read_bytes() == content:
                return f.name
        except OSError:  # gone while listed
            continue
    return None


def _fresh(folder: Path, stem: str, suffix: str) -> Path:
    """A new file name in ``folder`` (``stem.png``, ``stem-2.png``...); call it with the
    project's lock held (:meth:`Studio.project_lock`), so that no other upload takes the name."""
    folder.mkdir(parents=True, exist_ok=True)
    stem = stem.replace(" ", "_") or "frame"
    dest, k = folder / f"{stem}{suffix}", 2
    while dest.exists():
        dest, k = folder / f"{stem}-{k}{suffix}", k + 1
    return dest


__all__ = ["create_studio", "Studio", "Project", "is_run"]
