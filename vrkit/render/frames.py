"""Frames from rendered scenes: images, depth, labels, boxes with visibility, lidar; cached on disk.

Shared by every renderable adapter (``procedural``, ``usd``): an adapter says which scenes and
times make a split, and :class:`RenderedFrames` renders each frame on first read, stores its
arrays under :func:`vrkit.cache.cache_root` and reads them back after that. A cached frame that
fails to read (truncated, zeroed, overwritten: an ``.npz`` checks each array's CRC-32) is named in
one warning line and rendered again.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import sys
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence

import numpy as np
import torch

from vrkit.cache import atomic_write_bytes, cache_root, file_lock, stable_hash
from vrkit.data.boxes import Boxes3D
from vrkit.data.frame import Frame
from vrkit.render.lidar import Lidar, sparse_depth
from vrkit.render.renderer import Renderer
from vrkit.render.usd import StageContents, boxes_at

__all__ = ["RENDER_VERSION", "FrameSettings", "FrameEntry", "RenderedFrames", "render_arrays", "frame_from_arrays", "SceneLoader",
           "render_ahead"]

#: Lock files of scenes being rendered, one per scene, in each namespace's cache folder.
LOCKS = ".locks"

#: Bump when rendering changes what a cached frame contains.
RENDER_VERSION = "render-2"


@dataclass(frozen=True)
class FrameSettings:
    """What a rendered frame contains.

    Args:
        lidar: simulate the roof lidar (points and per-camera sparse depth).
        lidar_azimuth_steps: lidar firings per revolution.
        label_range: boxes farther than this (metres, horizontally from the ego) are left out.
        shadows: cast shadow rays.
        cache: store rendered frames on disk.
    """

    lidar: bool = True
    lidar_azimuth_steps: int = 1024
    label_range: float = 60.0
    shadows: bool = True
    cache: bool = True

    def to_dict(self) -> dict:
        return {"lidar": self.lidar, "lidar_azimuth_steps": self.lidar_azimuth_steps, "label_range": self.label_range, "shadows": self.shadows}


@dataclass(frozen=True)
class FrameEntry:
    """One frame of a split: which scene (a key the loader understands), which time, and the
    rig it is taken with."""

    scene: Any
    index: int
    time: float
    rig: Any
    token: str = ""


class SceneLoader:
    """Loads scenes by key and keeps the last few in memory (reading a stage and building its
    BVH costs far more than a frame)."""

    def __init__(self, load: Callable[[Any], StageContents], keep: int = 2) -> None:
        self._load = load
        self._keep = keep
        self._memo: OrderedDict = OrderedDict()
        self._pid = os.getpid()

    def __getstate__(self) -> dict:
        # Loaded scenes hold Embree state that neither pickles nor survives a fork: reload them.
        return {"_load": self._load, "_keep": self._keep}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["_load"], state["_keep"])

    def __call__(self, key: Any, shadows: bool = True) -> tuple[StageContents, Renderer]:
        if self._pid != os.getpid():  # a forked data-loader worker: the parent's BVHs are unusable
            self._memo.clear()
            self._pid = os.getpid()
        k = (stable_hash(key), shadows)
        if k in self._memo:
            self._memo.move_to_end(k)
            return self._memo[k]
        contents = self._load(key)
        value = (contents, Renderer(contents.scene, shadows=shadows))
        self._memo[k] = value
        while len(self._memo) > self._keep:
            self._memo.popitem(last=False)
        return value


def render_arrays(renderer: Renderer, rig, time: float, world_T_ego: np.ndarray, settings: FrameSettings) -> dict[str, np.ndarray]:
    """Render one frame into plain arrays (what the cache stores)."""
    out = renderer.render(rig, time, world_T_ego)
    center, size, rot, cats, insts = boxes_at(renderer.scene, time, world_T_ego)
    keep = np.hypot(center[:, 0], center[:, 1]) <= settings.label_range if len(center) else np.zeros(0, bool)
    vis = np.array([out.visibility(int(i)) for i in insts[keep]], dtype=np.float64)
    arrays = {
        "rgb": np.clip(np.rint(out.rgb * 255), 0, 255).astype(np.uint8),
        "depth": out.depth.astype(np.float32),
        "semantic": out.semantic.astype(np.int16),
        "instance": out.instance.astype(np.int32),
        "ego_pose": np.asarray(world_T_ego, dtype=np.float64),
        "box_center": center[keep],
        "box_size": size[keep],
        "box_rotation": rot[keep],
        "box_category": np.array([c for c, k in zip(cats, keep) if k], dtype=str),
        "box_instance": insts[keep],
        "box_visibility": vis,
        "time": np.array(time),
    }
    if settings.lidar:
        lidar = Lidar(azimuth_steps=settings.lidar_azimuth_steps)
        pts = lidar.scan(renderer, world_T_ego, time)
        arrays["lidar_points"] = pts
        arrays["lidar_depth"] = np.stack([sparse_depth(pts, cam) for cam in rig.cameras])
    return arrays


def frame_from_arrays(arrays: dict[str, np.ndarray], rig, *, scene: str, token: str, neighbours: dict[int, int]) -> Frame:
    """A :class:`~vrkit.data.Frame` from :func:`render_arrays` output."""
    per_cam = lambda a, dtype: torch.from_numpy(np.ascontiguousarray(a)).to(dtype).unsqueeze(1)
    boxes = Boxes3D(
        center=torch.from_numpy(np.asarray(arrays["box_center"], dtype=np.float64).reshape(-1, 3)),
        size=torch.from_numpy(np.asarray(arrays["box_size"], dtype=np.float64).reshape(-1, 3)),
        rotation=torch.from_numpy(np.asarray(arrays["box_rotation"], dtype=np.float64).reshape(-1, 3, 3)),
        category=tuple(str(c) for c in arrays["box_category"]),
        instance=torch.from_numpy(np.asarray(arrays["box_instance"], dtype=np.int64).reshape(-1)),
        visibility=torch.from_numpy(np.asarray(arrays["box_visibility"], dtype=np.float64).reshape(-1)),
    )
    return Frame(
        images=torch.from_numpy(arrays["rgb"].astype(np.float32) / 255.0),
        rig=rig,
        boxes=boxes,
        ego_pose=arrays["ego_pose"],
        scene=scene,
        timestamp=float(arrays["time"]),
        token=token,
        depth=per_cam(arrays["depth"], torch.float32),
        lidar_depth=per_cam(arrays["lidar_depth"], torch.float32) if "lidar_depth" in arrays else None,
        lidar_points=torch.from_numpy(arrays["lidar_points"]) if "lidar_points" in arrays else None,
        semantics=per_cam(arrays["semantic"], torch.int64),
        instances=per_cam(arrays["instance"], torch.int64),
        valid=_lens_mask(rig),
        neighbours=neighbours,
    )


def _lens_mask(rig) -> torch.Tensor | None:
    """``[N, 1, H, W]`` pixels inside each camera's field of view; None when all are (pinholes)."""
    masks = [cam.fov_mask() for cam in rig.cameras]
    if all(bool(m.all()) for m in masks):
        return None
    return torch.stack(masks).unsqueeze(1)


class RenderedFrames(Sequence[Frame]):
    """A lazy, indexable sequence of rendered frames (what ``DatasetAdapter.frames`` returns).

    Args:
        entries: the frames, in order; consecutive entries of one scene are temporal neighbours.
        loader: turns an entry's scene key into ``(StageContents, Renderer)``.
        settings: what each frame contains.
        namespace: cache folder name (the adapter's name).
        version: extra text in the cache key (the adapter's code version).
    """

    def __init__(self, entries: list[FrameEntry], loader: SceneLoader, settings: FrameSettings, namespace: str, version: str = "") -> None:
        self.entries = list(entries)
        self.loader = loader
        self.settings = settings
        self.namespace = namespace
        self.version = version
        self._neighbours = []
        for k, e in enumerate(self.entries):
            nb = {}
            for off in (-1, 1):
                j = k + off
                if 0 <= j < len(self.entries) and self.entries[j].scene == e.scene and self.entries[j].index == e.index + off:
                    nb[off] = j
            self._neighbours.append(nb)

    def __len__(self) -> int:
        return len(self.entries)

    def cache_path(self, k: int):
        e = self.entries[k]
        key = stable_hash({"scene": e.scene, "index": e.index, "time": e.time, "rig": e.rig.to_dict(),
                           "settings": self.settings.to_dict(), "version": [RENDER_VERSION, self.version]})
        return cache_root() / self.namespace / "frames" / key[:2] / f"{key}.npz"

    def arrays(self, k: int) -> dict[str, np.ndarray]:
        """The cached arrays of frame ``k`` (rendered now if missing, or again if damaged)."""
        path = self.cache_path(k)
        if self.settings.cache and path.is_file():
            cached = read_cached(path)
            if cached is not None:
                return cached
        return _render_entry(self.loader, self.entries[k], self.settings, path if self.settings.cache else None)

    def __getitem__(self, k):  # type: ignore[override]
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        if k < 0:
            k += len(self)
        if not 0 <= k < len(self):
            raise IndexError(f"frame index {k} out of range for {len(self)} frames")
        e = self.entries[k]
        return frame_from_arrays(self.arrays(k), e.rig, scene=str(e.token.rsplit("/", 1)[0]), token=e.token, neighbours=dict(self._neighbours[k]))

    def render_all(self, progress: bool = True) -> None:
        """Render (and cache) every frame, with a progress bar."""
        from tqdm import tqdm

        for k in tqdm(range(len(self)), desc=f"render {self.namespace}", unit="frame", disable=not progress):
            self.arrays(k)

    def missing(self) -> list[int]:
        """Indices of the frames not in the render cache yet (all of them when caching is off)."""
        return [k for k in range(len(self)) if not (self.settings.cache and self.cache_path(k).is_file())]


#: Arrays every cached frame holds (``lidar_*`` only where lidar is on).
CACHED_ARRAYS = ("rgb", "depth", "semantic", "instance", "ego_pose", "box_center", "box_size", "box_rotation",
                 "box_category", "box_instance", "box_visibility", "time")


def read_cached(path, warn: Callable[[str], None] | None = None) -> dict[str, np.ndarray] | None:
    """The arrays of the cached frame at ``path``, or None (after one warning line) when it is damaged.

    A cached frame is an ``.npz``: a zip whose members each carry their size and CRC-32, which
    reading checks, so a truncated, zeroed or overwritten file fails to read instead of serving
    wrong pixels. The damaged file is removed, for the caller to render the frame again."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
        missing = [name for name in CACHED_ARRAYS if name not in arrays]
        if missing:
            raise ValueError(f"it lacks {', '.join(missing)}")
        return arrays
    except FileNotFoundError:  # another run replaced it meanwhile: render it, as if never cached
        return None
    except Exception as err:  # noqa: BLE001 - whatever numpy or zipfile make of a damaged file
        reason = " ".join(str(err).split()) or type(err).__name__
        (warn or _warn)(f"vrkit: warning: render cache file {path} is damaged ({type(err).__name__}: {reason}); "
                        "rendering that frame again")
        with contextlib.suppress(OSError):
            os.unlink(path)
        return None


def _warn(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _render_entry(loader: SceneLoader, e: FrameEntry, settings: FrameSettings, path) -> dict[str, np.ndarray]:
    """Render one frame; store its arrays at ``path`` (None: not cached)."""
    contents, renderer = loader(e.scene, settings.shadows)
    ego = contents.scene.ego.at(e.time) if contents.scene.ego is not None else np.eye(4)
    arrays = render_arrays(renderer, e.rig, e.time, ego, settings)
    if path is not None:
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())
    return arrays


#: One scene's uncached frames, across every frame set that shows it:
#: ``(loader, [(entry, settings, path)], lock file)``.
_SceneJob = tuple[SceneLoader, list[tuple[FrameEntry, FrameSettings, Any]], Path]


def _render_scene(job: _SceneJob) -> int:
    """Render a scene's frames under its lock; return how many this process rendered.

    Two runs that need the same uncached scene (two terminals, two recipes sharing the cache)
    would both render it: the second waits for the first and then renders only what is still
    missing, usually nothing."""
    loader, items, lock = job
    scene = items[0][0].token.rsplit("/", 1)[0] or "a scene"

    def waiting(holder: str) -> None:
        _warn(f"vrkit: {scene} is being rendered by another run (pid {holder}); waiting for it, to reuse its "
              f"frames (lock {lock})")

    rendered = 0
    with file_lock(lock, waiting):
        for entry, settings, path in items:
            if not Path(path).is_file():
                _render_entry(loader, entry, settings, path)
                rendered += 1
    return rendered


@contextlib.contextmanager
def _sigint_blocked() -> Iterator[None]:
    """SIGINT held back from this thread for the block, and from every process started in it.

    A Ctrl-C in the terminal goes to every process of the run; a render worker that received it
    printed a 20-line ``KeyboardInterrupt`` traceback above ``vrkit: interrupted``. Started with
    SIGINT blocked (the mask survives the spawn's exec), workers never receive it; this process
    receives one that came meanwhile as soon as the block ends."""
    mask = getattr(signal, "pthread_sigmask", None)
    if mask is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    mask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        mask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _as_completed(futures) -> Iterator:
    """``concurrent.futures.as_completed``, waking twice a second: a Ctrl-C that the kernel handed
    to another of this process's threads is only acted on when the main thread wakes, which
    ``as_completed`` alone does when the next scene is finished, perhaps minutes later."""
    from concurrent.futures import FIRST_COMPLETED, wait

    pending = set(futures)
    while pending:
        finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
        yield from finished


def _worker_init() -> None:
    # One torch thread per worker: the workers already fill the cores, and the renderer's torch
    # work (camera rays) is tiny.
    torch.set_num_threads(1)


class RenderedAhead(NamedTuple):
    """What :func:`render_ahead` did: frames written, scenes loaded, processes that rendered them."""

    frames: int
    scenes: int
    processes: int


def _scene_jobs(sets: Sequence[RenderedFrames]) -> list[_SceneJob]:
    """The uncached frames of ``sets`` (caching on), one job per scene, the longest first
    (the pool's tail is short)."""
    jobs: dict[tuple, _SceneJob] = {}
    for frames in sets:
        if not frames.settings.cache:
            continue
        for k in frames.missing():
            e = frames.entries[k]
            path = frames.cache_path(k)
            scene = stable_hash(e.scene)
            key = (id(frames.loader), scene, frames.settings.shadows)
            lock = path.parents[2] / LOCKS / f"{scene}-{'shadows' if frames.settings.shadows else 'flat'}"
            jobs.setdefault(key, (frames.loader, [], lock))[1].append((e, frames.settings, path))
    return sorted(jobs.values(), key=lambda job: -len(job[1]))


def render_ahead(sets: Sequence[RenderedFrames], workers: int = 1, progress: Callable[[int, int], None] | None = None) -> RenderedAhead:
    """Render into the cache every frame of ``sets`` that is not there yet, scene by scene.

    Reading a scene and building its BVH costs as much as rendering dozens of frames, and the
    frame sets of a run (one per rig and split) show the same scenes: each scene is loaded once
    for all of them. With ``workers > 1`` scenes render in that many processes (spawned: a forked
    child would inherit the parent's Embree and OpenMP threads, which do not survive a fork).
    Frames are written where :meth:`RenderedFrames.arrays` finds them, each atomically, so an
    interrupted pass loses nothing already written.

    Args:
        sets: frame sets with caching on (others are skipped: their frames render when read).
        workers: processes; 1 renders in this one.
        progress: called with ``(frames done, frames to do)`` after each scene.

    Each scene renders under a lock (:func:`vrkit.cache.file_lock`, one file per scene under
    ``<cache>/<namespace>/.locks/``), as stages do: a second run that needs the same scene
    waits, then renders only the frames still missing.

    Returns:
        ``(frames rendered, scenes loaded, processes)``: 1 process where there was at most one
        scene, or the scenes' loader cannot be sent to another process. Frames another run
        rendered meanwhile are not counted.
    """
    import pickle

    todo = _scene_jobs(sets)
    total = sum(len(job[1]) for job in todo)
    done = rendered = 0
    if workers > 1 and len(todo) > 1:
        try:
            pickle.dumps(todo[0])
        except Exception:  # noqa: BLE001 - a loader that cannot travel renders here
            workers = 1
    if workers <= 1 or len(todo) <= 1:
        for job in todo:
            rendered += _render_scene(job)
            done += len(job[1])
            if progress:
                progress(done, total)
        return RenderedAhead(rendered, len(todo), 1)
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    failed: list[_SceneJob] = []
    processes = min(workers, len(todo))
    with ProcessPoolExecutor(max_workers=processes, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_worker_init) as pool:
        try:
            with _sigint_blocked():  # the pool spawns its workers while submitting
                futures = {pool.submit(_render_scene, job): job for job in todo}
            for future in _as_completed(futures):
                try:
                    rendered += future.result()
                    done += len(futures[future][1])
                except Exception:  # noqa: BLE001 - rendered again here, where its error (if any) is raised as it is
                    failed.append(futures[future])
                    continue
                if progress:
                    progress(done, total)
        except KeyboardInterrupt:
            # The workers never see Ctrl-C (see _sigint_blocked): end them here, mid-frame. Each
            # frame is written atomically, so what they leave is whole frames and temporary files.
            for process in list((getattr(pool, "_processes", None) or {}).values()):
                process.kill()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    if failed:
        import warnings

        warnings.warn(f"{len(failed)} of {len(todo)} scene(s) failed in a render worker; rendering them in this process", RuntimeWarning, stacklevel=2)
    for job in failed:
        rendered += _render_scene(job)
        done += len(job[1])
        if progress:
            progress(done, total)
    return RenderedAhead(rendered, len(todo), processes)
