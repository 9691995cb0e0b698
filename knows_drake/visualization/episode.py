"""EpisodeVisualization: Meshcat (live and recorded) and videos of SafeLIBERO episodes, hooked to
an EpisodeRunner through its `on_step(step, scene, context)` callback."""

from __future__ import annotations

from pathlib import Path

from knows_drake.visualization.meshcat_episode import MeshcatEpisodeRecorder
from knows_drake.visualization.scene_geometry import object_points, table_top
from knows_drake.visualization.video import EpisodeVideo

# The LIBERO table seen from above its far corner, facing the robot (W: the robot's base lies
# towards -x, z up; the table top is at about z = 0.9 m).
CAMERA_IN_WORLD = (0.5, 0.55, 1.55)
CAMERA_TARGET = (-0.1, 0.05, 0.95)


def episode_stem(result_or_scenario, method: str | None = None) -> str:
    """A file name for one episode: <method>_<suite>_<task>_<level>_<episode>."""
    method = method or getattr(result_or_scenario, "method", None)
    key = result_or_scenario.key.replace("/", "_")
    return f"{method}_{key}" if method else key


class EpisodeVisualization:
    """Watches episodes: `meshcat` (a pydrake Meshcat, or True to start one and print its URL)
    draws each tick live; `html_path` saves each episode's Meshcat recording as one
    self-contained HTML page; `video_dir` writes one MP4 per episode (agent view and wrist,
    overlays: knows_drake.visualization.video). `video_options` go to EpisodeVideo,
    `drawing_options` to MeshcatFilterDrawing.

    `html_path` may hold "{stem}" (the episode's episode_stem); without it, every episode
    writes the same file. Use:

        viz = EpisodeVisualization(meshcat=True, html_path="out/{stem}.html", video_dir="out")
        result = viz.run(runner, scenario)      # or, by hand:
        viz.attach(runner); viz.begin(scenario)
        result = runner.run(scenario, on_step=viz.on_step); viz.finish(result)
    """

    def __init__(
        self,
        *,
        meshcat=None,
        html_path: Path | str | None = None,
        video_dir: Path | str | None = None,
        video_options: dict | None = None,
        drawing_options: dict | None = None,
    ):
        if meshcat is True or (meshcat is None and html_path is not None):
            from pydrake.geometry import Meshcat

            live = meshcat is True  # asked for: say where to look
            meshcat = Meshcat()
            if live:
                print(f"Meshcat: {meshcat.web_url()}", flush=True)
        self.meshcat = meshcat or None
        self.html_path = None if html_path is None else str(html_path)
        self.video_dir = None if video_dir is None else Path(video_dir)
        self._video_options = dict(video_options or {})
        self._drawing_options = dict(drawing_options or {})
        self._runner = None
        self._recorder = None
        self._video = None
        self.last_video = None  # the EpisodeVideo of the last finished episode (its cpu_s)
        self._scenario = None
        self._scene_drawn = False
        self.written: list[Path] = []  # every file written so far
        self.errors: list[str] = []  # drawing failures (the episode went on)

    def attach(self, runner) -> EpisodeVisualization:
        """Binds to an EpisodeRunner (its diagram and method); returns self."""
        self._runner = runner
        self._recorder = None
        if self.meshcat is not None:
            self._recorder = MeshcatEpisodeRecorder(
                self.meshcat, runner.diagram, **self._drawing_options
            )
        return self

    def begin(self, scenario) -> None:
        """Starts an episode of `scenario` (call before runner.run)."""
        if self._runner is None:
            raise RuntimeError("EpisodeVisualization: attach(runner) first")
        self._scenario = scenario
        self._scene_drawn = False
        if self._recorder is not None:
            self._recorder.begin(scenario)
            self.meshcat.SetCameraPose(CAMERA_IN_WORLD, CAMERA_TARGET)
            for path in ("/Grid", "/Axes"):
                self.meshcat.SetProperty(path, "visible", False)
        if self.video_dir is not None:
            path = self.video_dir / f"{episode_stem(scenario, self._runner.method)}.mp4"
            self._video = EpisodeVideo(
                path,
                self._runner.diagram,
                target=scenario.target_object,
                destination=scenario.destination,
                **{"max_steps": scenario.max_steps, **self._video_options},
            )

    def on_step(self, step: int, scene, context) -> None:
        """The runner's on_step hook. A part that fails is reported and stops drawing; the
        episode goes on (what an episode measures must not depend on being watched)."""
        if self._recorder is not None:
            try:
                if not self._scene_drawn:  # the scene has been reset by now: shapes are valid
                    self._recorder.drawing.SetSceneGeometry(object_points(scene), table_top(scene))
                    self._scene_drawn = True
                self._recorder.on_step(step, scene, context)
            except Exception as error:  # noqa: BLE001
                self._fail("meshcat", step, error)
                self._recorder = None
        if self._video is not None:
            try:
                self._video.on_step(step, scene, context)
            except Exception as error:  # noqa: BLE001
                self._fail("video", step, error)
                self.written.append(self._video.close())
                self._video = None

    def _fail(self, part: str, step: int, error: Exception) -> None:
        import traceback

        traceback.print_exc()
        self.errors.append(f"{part}, step {step}: {type(error).__name__}: {error}")

    def finish(self, result=None) -> list[Path]:
        """Ends the episode: saves the recording and closes the video; returns the paths
        written for it."""
        written = []
        if self._recorder is not None:
            html = None
            if self.html_path is not None:
                stem = episode_stem(result or self._scenario, self._runner.method)
                html = self.html_path.format(stem=stem)
            path = self._recorder.finish(html)
            if path is not None:
                written.append(path)
        if self._video is not None:
            written.append(self._video.close())
            self.last_video, self._video = self._video, None
        self.written.extend(written)
        return written

    def run(self, runner, scenario):
        """One episode of `scenario` with `runner`, visualized; returns its EpisodeResult."""
        if runner is not self._runner:
            self.attach(runner)
        self.begin(scenario)
        result = runner.run(scenario, on_step=self.on_step)  # never raises for the episode
        self.finish(result)
        return result
