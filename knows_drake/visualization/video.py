"""Episode videos: agent view and wrist side by side, with what the filter saw drawn on them.

Each frame (one per control step) shows, on both cameras, the silhouette of every object
ellipsoid (coloured by role: knows_drake.visualization.roles) projected with the camera's
intrinsics and pose, on the agent view the policy's attention heat map (KNOWS) and the named
target, and below a strip of each obstacle's barrier value h over the last steps (the red line
is h = 0: the plane no longer certifies the clearance). Written with PyAV (FFmpeg's libx264, the
writer lerobot's video datasets use).

What a frame costs is mostly its two camera renders (on a software renderer tens of
milliseconds each, whatever the image size: the meshes' vertices, not the pixels, take the
time), and those are free where the method reads both cameras at that step anyway (a tracker
every step, a VLA at each chunk's inference): the scene renders each camera once per step and
keeps the images. So by default the video chooses its frames to fit a budget: a frame is written
when its cost (measured so far: renders it would add, overlays, encoding) keeps the video's own
time within `budget` of the episode's, counted both in process CPU time and in wall time. Where
the method renders every step that is every frame; where it renders nothing the video plays at
a lower frame rate. Each frame is stamped with its control step, so the video plays in real
time whatever frames it holds.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from knows_drake.attention.target import Visibility, project_ellipsoids, rasterise_scene
from knows_drake.values import AGENTVIEW, WRIST
from knows_drake.visualization.probe import DiagramProbe
from knows_drake.visualization.roles import ROLE_RGBA, object_roles

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_WHITE = (255, 255, 255)


def _process_and_wall_time() -> tuple[float, float]:
    return time.process_time(), time.perf_counter()


def _rgb255(rgba) -> tuple[int, int, int]:
    return tuple(int(round(255 * c)) for c in rgba[:3])


def _label_color(label: str) -> tuple[int, int, int]:
    """A stable, saturated colour per obstacle name (the strip's lines)."""
    hue = zlib.crc32(label.encode()) % 180
    hsv = np.array([[[hue, 200, 255]]], np.uint8)
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])


def silhouette_labels(ellipsoids: dict, camera, grid_size: int = 16) -> np.ndarray:
    """(H, W) index into `ellipsoids` of the front-most ellipsoid each pixel sees (-1: none),
    from the exact projected outlines (knows_drake.attention.target)."""
    height, width = int(camera.height), int(camera.width)
    if not ellipsoids:
        return np.full((height, width), -1, np.int64)
    values = list(ellipsoids.values())
    silhouettes = project_ellipsoids(
        np.array([e.center for e in values]),
        np.array([e.rotation for e in values]),
        np.array([e.semi_axes for e in values]),
        camera,
    )
    labels = rasterise_scene(silhouettes, height, width, grid_size).labels
    # Ellipsoids around the camera cover every pixel's ray: leave them out of the picture.
    inside = [i for i, s in enumerate(silhouettes.status) if s is Visibility.CAMERA_INSIDE]
    if inside:
        labels = np.where(np.isin(labels, inside), -1, labels)
    return labels


def outline(labels: np.ndarray) -> np.ndarray:
    """Pixels on the border of each label region (bool, same shape)."""
    edge = np.zeros(labels.shape, bool)
    edge[1:, :] |= labels[1:, :] != labels[:-1, :]
    edge[:-1, :] |= labels[:-1, :] != labels[1:, :]
    edge[:, 1:] |= labels[:, 1:] != labels[:, :-1]
    edge[:, :-1] |= labels[:, :-1] != labels[:, 1:]
    return edge & (labels >= 0)


class EpisodeVideo:
    """Writes one episode's MP4 from the runner's on_step: `on_step(step, scene, context)`,
    then `close()`.

    Args:
        path: the .mp4 to write.
        diagram: the episode's SafeLIBERO diagram (read through DiagramProbe).
        target, destination: the task's objects (roles where the method names no target).
        cameras: the two views, left to right.
        view_size: each view's side in the video (the renders are scaled up to it).
        strip_height: the barrier strip's height in pixels; strip_steps: the steps it spans.
        h_range: the barrier values (m) the strip spans, bottom to top.
        fps: the control rate (frames are stamped with their step: the video plays in real
            time).
        stride: a frame every `stride` steps, whatever it costs; None (the default): the
            frames that fit `budget`.
        budget: with stride None, the share of the episode's time (CPU and wall, without the
            video's own) that the video's own work may add: the renders it asks for, its
            overlays and encoding. Frames whose images the step has rendered already cost only
            the overlays and encoding, so they fit more often. The first step always has a
            frame. The barrier strip keeps every step either way. The default leaves room
            below a 20 % target for what the video slows down without being its own work
            (benchmarks/RESULTS.md, "Episode video overhead").
        max_steps: the episode's step limit. At the step an episode ends (this one, or the
            task done: `scene.success()`) the runner evaluates no further tick, so neither does
            the video: its last frame shows the previous tick's filter values.
        crf, preset: libx264's quality and speed (one encoder thread: its time is the
            video's, and the 2-core CPU is not oversubscribed).
        clock: returns (CPU, wall) seconds now; by default the process's CPU time and the
            performance counter. A test passes its own to make the choice of frames exact.
    """

    def __init__(
        self,
        path: Path | str,
        diagram,
        *,
        target: str | None = None,
        destination: str | None = None,
        cameras: tuple[str, str] = (AGENTVIEW, WRIST),
        view_size: int = 256,
        strip_height: int = 80,
        strip_steps: int = 200,
        h_range: tuple[float, float] = (-0.02, 0.2),
        fps: float = 20.0,
        stride: int | None = None,
        budget: float = 0.12,
        max_steps: int | None = None,
        crf: int = 23,
        preset: str = "veryfast",
        clock: Callable[[], tuple[float, float]] | None = None,
    ):
        import av

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._probe = DiagramProbe(diagram)
        self._tick = None  # the last tick read
        self._max_steps = max_steps
        self._task = (target, destination)
        self._cameras = cameras
        self._view = int(view_size) // 2 * 2
        self._strip_height = int(strip_height) // 2 * 2
        self._strip_steps = int(strip_steps)
        self._h_range = h_range
        self._history: dict[str, list[tuple[int, float]]] = {}
        self._stops: list[int] = []
        self._grid = None  # the latest attention grid (held between inferences)
        self.frames = 0
        self.frame_steps: list[int] = []  # the control step of each frame written
        if stride is not None and int(stride) < 1:
            raise ValueError(f"EpisodeVideo: stride must be at least 1, got {stride}")
        if not budget > 0:
            raise ValueError(f"EpisodeVideo: budget must be positive, got {budget}")
        self._stride = None if stride is None else int(stride)
        self._budget = float(budget)
        # Process CPU seconds (and wall seconds) per part: reading the tick (evaluations the
        # diagram shares: not the video's own), the renders the video asks for (the cameras
        # the step had not rendered), drawing the overlays, encoding.
        self.cpu_s = {"reading": 0.0, "rendering": 0.0, "drawing": 0.0, "encoding": 0.0}
        self.wall_s = dict.fromkeys(self.cpu_s, 0.0)
        self.renders = 0  # camera renders the video asked for
        self._now = clock or _process_and_wall_time
        self._start = self._now()
        self.width = self._view * len(cameras)
        self.height = self._view + self._strip_height
        fps = Fraction(fps).limit_denominator(1000)
        self._time_base = 1 / fps  # a frame's timestamp: its control step
        self._container = av.open(str(self.path), mode="w")
        self._stream = self._container.add_stream(
            "libx264",
            rate=fps / (self._stride or 1),
            options={"crf": str(crf), "preset": preset, "threads": "1"},
        )
        self._stream.width, self._stream.height = self.width, self.height
        self._stream.pix_fmt = "yuv420p"
        self._stream.codec_context.time_base = self._time_base
        self._last_pts = -1
        self._av = av

    # ------------------------------------------------------------------ drawing

    def _draw_view(self, rgb, info, ellipsoids, roles, named_target, attention) -> np.ndarray:
        size = self._view
        image = cv2.resize(np.asarray(rgb), (size, size), cv2.INTER_LINEAR)
        if attention is not None:
            grid = np.asarray(attention, dtype=float)
            weight = cv2.resize(grid / max(grid.max(), 1e-12), (size, size), cv2.INTER_LINEAR)
            heat = cv2.applyColorMap((255 * weight).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
            alpha = 0.6 * weight[..., None]
            image = (image * (1 - alpha) + heat * alpha).astype(np.uint8)
        labels = silhouette_labels(ellipsoids, info)
        labels = cv2.resize(labels.astype(np.int32), (size, size), interpolation=cv2.INTER_NEAREST)
        edge = outline(labels)
        names = list(ellipsoids)
        palette = np.array([_rgb255(ROLE_RGBA[roles[n]]) for n in names] + [(0, 0, 0)], np.uint8)
        image[edge] = palette[labels[edge]]
        if named_target in ellipsoids:  # the target's name at its silhouette's top
            rows, cols = np.nonzero(labels == names.index(named_target))
            if len(rows):
                origin = (int(cols.min()), max(int(rows.min()) - 3, 10))
                cv2.putText(image, named_target, origin, _FONT, 0.35, _WHITE, 1, cv2.LINE_AA)
        cv2.putText(image, info.name, (4, size - 6), _FONT, 0.35, _WHITE, 1, cv2.LINE_AA)
        return image

    def _draw_strip(self, step: int) -> np.ndarray:
        """Each obstacle's h over the last `strip_steps` steps (right), its name and latest
        value (left); magenta ticks mark emergency stops."""
        width, height = self.width, self._strip_height
        strip = np.full((height, width, 3), 24, np.uint8)
        legend = min(200, width // 2)
        plot = width - legend
        lo, hi = self._h_range
        first = max(0, step - self._strip_steps)

        def xy(k, h):
            x = legend + (k - first) / max(self._strip_steps, 1) * (plot - 1)
            y = (hi - np.clip(h, lo, hi)) / (hi - lo) * (height - 1)
            return int(round(x)), int(round(y))

        zero = xy(first, 0.0)[1]
        cv2.line(strip, (legend, zero), (width - 1, zero), (200, 40, 40), 1)
        for k in self._stops:
            if k >= first:
                x = xy(k, 0.0)[0]
                cv2.line(strip, (x, 0), (x, height - 1), (255, 0, 160), 1)
        # The obstacles nearest their limit first, as many as the legend holds.
        latest = sorted(self._history.items(), key=lambda item: item[1][-1][1])
        for row, (label, points) in enumerate(latest):
            shown = [xy(k, h) for k, h in points if k >= first]
            if not shown:
                continue
            color = _label_color(label)
            cv2.polylines(strip, [np.array(shown, np.int32)], False, color, 1, cv2.LINE_AA)
            if 11 * (row + 1) < height:
                text = f"{label[:20]} {100 * points[-1][1]:5.1f} cm"
                cv2.putText(strip, text, (4, 11 * (row + 1)), _FONT, 0.3, color, 1, cv2.LINE_AA)
        cv2.putText(strip, "h", (legend + 2, 10), _FONT, 0.3, _WHITE, 1, cv2.LINE_AA)
        return strip

    # ------------------------------------------------------------------ choosing frames

    def _own(self) -> tuple[float, float]:
        """(CPU, wall) seconds of the video's own work so far."""
        parts = ("rendering", "drawing", "encoding")
        return sum(self.cpu_s[k] for k in parts), sum(self.wall_s[k] for k in parts)

    def _fits_budget(self, scene) -> bool:
        """Whether a frame now keeps the video's own time within the budget (both clocks),
        its cost estimated from the frames and renders so far."""
        if not self.frames:
            return True
        rendered = getattr(scene, "rendered", None)
        missing = sum(1 for c in self._cameras if rendered is None or not rendered(c))
        own = self._own()
        now = self._now()
        elapsed = (now[0] - self._start[0], now[1] - self._start[1])
        for spent, total, part in zip(own, elapsed, (self.cpu_s, self.wall_s), strict=True):
            per_render = part["rendering"] / self.renders if self.renders else 0.0
            per_frame = (part["drawing"] + part["encoding"]) / self.frames
            # A frame that renders keeps one frame's overlays in reserve, so that the next step
            # already rendered (a VLA's inference) still fits.
            cost = missing * per_render + per_frame * (2 if missing else 1)
            if spent + cost > self._budget * (total - spent):
                return False
        return True

    def _clock(self, part: str, since: tuple[float, float]) -> tuple[float, float]:
        now = self._now()
        self.cpu_s[part] += now[0] - since[0]
        self.wall_s[part] += now[1] - since[1]
        return now

    # ------------------------------------------------------------------ the hook

    def _ends(self, step: int, scene) -> bool:
        """Whether the episode ends at this step (its last step, or the task done): the runner
        stops before the tick at this step."""
        if self._max_steps is not None and step >= self._max_steps:
            return True
        success = getattr(scene, "success", None)  # computed at this step anyway (the runner's)
        return bool(success()) if success is not None else False

    def on_step(self, step: int, scene, context) -> None:
        start = self._now()
        if self._tick is not None and self._ends(step, scene):
            # The episode never runs this tick: evaluating it (a VLA's inference, the tracker,
            # the filter) would be the video's work alone. The last frame keeps the last tick's.
            view = self._tick
        else:
            view = self._tick = self._probe.read(context)
            status = view.filter_status
            for label, h in zip(status.obstacle_names, status.barrier_values, strict=False):
                self._history.setdefault(label, []).append((step, float(h)))
            if status.emergency_stop:
                self._stops.append(step)
            if view.attention is not None and view.attention.grid is not None:
                self._grid = view.attention.grid
        status = view.filter_status
        if self._stride is not None:
            take = (step - 1) % self._stride == 0
        else:
            take = self._fits_budget(scene)
        rendering = self._clock("reading", start)
        if not take:
            return
        rendered = getattr(scene, "rendered", None)
        self.renders += sum(1 for c in self._cameras if rendered is None or not rendered(c))
        images = {camera: scene.rgb(camera) for camera in self._cameras}
        drawing = self._clock("rendering", rendering)
        estimate = view.target_estimate
        named_target = estimate.target if estimate is not None else self._task[0]
        ellipsoids = view.ellipsoids()
        roles = object_roles(
            ellipsoids, (o.name for o in view.obstacles), named_target, self._task[1]
        )
        views = [
            self._draw_view(
                images[camera],
                scene.camera_info(camera),
                ellipsoids,
                roles,
                named_target,
                self._grid if camera == AGENTVIEW else None,
            )
            for camera in self._cameras
        ]
        frame = np.concatenate([np.concatenate(views, axis=1), self._draw_strip(step)], axis=0)
        caption = f"step {step}"
        if estimate is not None:
            caption += f"  target: {estimate.target or 'none (abstains)'}"
        if status.emergency_stop:
            caption += "  EMERGENCY STOP"
        cv2.putText(frame, caption, (4, 12), _FONT, 0.38, _WHITE, 1, cv2.LINE_AA)
        encoding = self._clock("drawing", drawing)
        self.write(frame, step)
        self._clock("encoding", encoding)

    def write(self, frame: np.ndarray, step: int | None = None) -> None:
        """Appends one (height, width, 3) uint8 RGB frame, shown from control step `step`
        (1 for the first step) until the next frame's; None: `stride` steps after the last."""
        pts = self._last_pts + (self._stride or 1) if step is None else int(step) - 1
        if pts <= self._last_pts:
            raise ValueError(f"EpisodeVideo: step {step} is not after the last frame's")
        video_frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        video_frame.pts, video_frame.time_base = pts, self._time_base
        for packet in self._stream.encode(video_frame):
            self._container.mux(packet)
        self._last_pts = pts
        self.frames += 1
        self.frame_steps.append(pts + 1)

    def close(self) -> Path:
        start = self._now()
        for packet in self._stream.encode(None):
            self._container.mux(packet)
        self._container.close()
        self._clock("encoding", start)
        return self.path


def read_video(path: Path | str) -> tuple[int, int, int]:
    """(frames, width, height) of a video file, decoded with PyAV."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames = sum(1 for _ in container.decode(stream))
        return frames, stream.codec_context.width, stream.codec_context.height


def frame_times(path: Path | str) -> list[float]:
    """Each decoded frame's presentation time in seconds (a video's frames need not be evenly
    spaced: EpisodeVideo stamps each with its control step)."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return [float(frame.pts * stream.time_base) for frame in container.decode(stream)]
