"""Records SafeLIBERO episodes in Meshcat (MeshcatFilterDrawing) and saves each as HTML."""

from __future__ import annotations

from pathlib import Path

from knows_drake.values import CONTROL_PERIOD
from knows_drake.visualization.meshcat_drawing import MeshcatFilterDrawing
from knows_drake.visualization.probe import DiagramProbe, filter_config_of


class MeshcatEpisodeRecorder:
    """Shows a runner's episodes in Meshcat and records each one (Meshcat's animation).

    If the runner's diagram holds a visualizer ("meshcat_visualizer": AddMeshcatVisualizer) it
    publishes by itself at the control period and this only manages the recording; otherwise
    (a diagram built without one) each `on_step` draws the tick read from the diagram's output
    ports (DiagramProbe): the same drawing, from the first control step on.
    """

    def __init__(self, meshcat, diagram, *, name: str = "meshcat_visualizer", **kwargs):
        self.meshcat = meshcat
        if diagram.HasSubsystemNamed(name):
            self.drawing = diagram.GetSubsystemByName(name).drawing
            self._probe = None
        else:
            kwargs.setdefault("filter_config", filter_config_of(diagram))
            self.drawing = MeshcatFilterDrawing(meshcat, **kwargs)
            self._probe = DiagramProbe(diagram)

    def begin(self, scenario=None) -> None:
        """Clears the drawing and starts recording a new episode."""
        self.drawing.Reset()
        if scenario is not None:
            self.drawing.SetTaskObjects(scenario.target_object, scenario.destination)
        self.meshcat.DeleteRecording()
        self.meshcat.StartRecording(frames_per_second=1.0 / CONTROL_PERIOD)

    def on_step(self, step: int, scene, root_context) -> None:
        if self._probe is not None:  # else the visualizer in the diagram publishes by itself
            self.drawing.Draw(self._probe.read(root_context))

    def finish(self, html_path: Path | str | None = None) -> Path | None:
        """Stops recording, makes it the scene's animation and, given a path, writes the
        self-contained HTML page (three.js and the recording inlined: opens with no server)."""
        self.meshcat.StopRecording()
        self.meshcat.PublishRecording()
        if html_path is None:
            return None
        path = Path(html_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(self.meshcat.StaticHtml())
        return path
