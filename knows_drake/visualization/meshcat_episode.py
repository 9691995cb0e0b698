"""Drives an EpisodeMeshcatVisualizer through SafeLIBERO episodes and saves each as HTML."""

from __future__ import annotations

from pathlib import Path

from knows_drake.values import CONTROL_PERIOD
from knows_drake.visualization.probe import DiagramProbe


class MeshcatEpisodeRecorder:
    """Shows a runner's episodes in Meshcat and records each one (Meshcat's animation).

    If the runner's diagram holds a visualizer ("meshcat_visualizer", AddMeshcatVisualizer) it
    publishes by itself at the control period; otherwise (a diagram already built without
    one) a visualizer of its own is fed at each `on_step` from the diagram's output ports
    (DiagramProbe) and published there: the same drawing, from the first control step on.
    """

    def __init__(self, meshcat, diagram, *, name: str = "meshcat_visualizer", **kwargs):
        from knows_drake.systems.meshcat_visualizer import (
            EpisodeMeshcatVisualizer,
            filter_config_of,
        )

        self.meshcat = meshcat
        if diagram.HasSubsystemNamed(name):
            self.visualizer = diagram.GetSubsystemByName(name)
            self._context = None
            self._probe = None
        else:
            kwargs.setdefault("filter_config", filter_config_of(diagram))
            self.visualizer = EpisodeMeshcatVisualizer(meshcat, **kwargs)
            self._context = self.visualizer.CreateDefaultContext()
            inputs = [
                self.visualizer.get_input_port(i).get_name()
                for i in range(self.visualizer.num_input_ports())
            ]
            self._probe = DiagramProbe(diagram, inputs)

    def begin(self, scenario=None) -> None:
        """Clears the drawing and starts recording a new episode."""
        self.visualizer.Reset()
        if scenario is not None:
            self.visualizer.SetTaskObjects(scenario.target_object, scenario.destination)
        self.meshcat.DeleteRecording()
        self.meshcat.StartRecording(frames_per_second=1.0 / CONTROL_PERIOD)

    def on_step(self, step: int, scene, root_context) -> None:
        if self._probe is None:
            return  # the visualizer in the diagram publishes by itself
        for quantity, value in self._probe.values(root_context).items():
            self.visualizer.GetInputPort(quantity).FixValue(self._context, value)
        self._context.SetTime(root_context.get_time())
        self.visualizer.ForcedPublish(self._context)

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
