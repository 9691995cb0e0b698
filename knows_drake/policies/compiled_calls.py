"""A function of tensors run at static shapes: under torch.compile, recorded into one CUDA graph,
or as it is, with its input signature fixed at warm-up.

Both VLA backends' compiled inference (pi0.5's chunk in `pi05_compiled`, the house VLA's in
`house_vla_compiled`) and their one-head attention grids run through `CapturedCall`: the modes
are the same, a call at other shapes is refused with `CompiledCallError` instead of recompiling
(seconds to minutes) or replaying a graph recorded for other shapes, compiled calls run under
torch.compiler's "fail_on_recompile" stance (so any other guard failure raises too), and
outputs are cloned out of graph memory, so one call's tensors survive the next.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence

import torch

from knows_drake.policies.pi05_config import PI05_COMPILE_MODES

# The torch.compile modes; the rest of the compile modes: "none" (the backend's eager path, not
# handled here) and "cudagraphs" (a CUDA graph of the uncompiled function). "uncompiled" runs
# the static function as it is (a reference for tests and a fallback for diagnosis).
COMPILE_MODES = PI05_COMPILE_MODES
TORCH_COMPILE_MODES = ("default", "reduce-overhead", "max-autotune")
STATIC_MODES = (*TORCH_COMPILE_MODES, "cudagraphs", "uncompiled")
assert set(STATIC_MODES) - {"uncompiled"} == set(COMPILE_MODES) - {"none"}
# Calls made at warm-up: the first compiles (or runs eagerly before a capture); cudagraph trees
# record on a later one.
WARMUP_CALLS = 3


class CompiledCallError(ValueError):
    """A compiled call that cannot run as captured (other shapes, another setting)."""


def check_mode(mode: str) -> None:
    if mode not in STATIC_MODES:
        raise ValueError(f"compile mode must be one of {STATIC_MODES}, got {mode!r}")


def synchronise(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class CudaGraph:
    """`function(*inputs)` recorded into one torch.cuda.CUDAGraph after `warmup` eager calls on
    a side stream (as torch.cuda.graphs' documentation does it); a call copies its inputs into
    the recorded ones, replays, and returns the recorded outputs (overwritten by the next)."""

    def __init__(
        self,
        function: Callable,
        inputs: Sequence[torch.Tensor],
        warmup: int = 2,
        error: type[CompiledCallError] = CompiledCallError,
    ):
        devices = {x.device for x in inputs}
        if any(device.type != "cuda" for device in devices) or len(devices) != 1:
            raise error(
                "compile mode 'cudagraphs' captures a CUDA graph: the model and its inputs must "
                f"be on one CUDA device, not {sorted(map(str, devices))}"
            )
        self.inputs = tuple(x.clone() for x in inputs)
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            for _ in range(warmup):
                function(*self.inputs)
        torch.cuda.current_stream().wait_stream(stream)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.outputs = function(*self.inputs)

    def __call__(self, *inputs):
        for recorded, value in zip(self.inputs, inputs, strict=True):
            recorded.copy_(value)
        self.graph.replay()
        return self.outputs


def torch_compile(function: Callable, mode: str) -> Callable:
    """torch.compile at static shapes, the whole function one graph."""
    return torch.compile(function, mode=mode, fullgraph=True, dynamic=False)


def _signature(tensors) -> tuple:
    return tuple((tuple(x.shape), x.dtype, x.device) for x in tensors)


def _describe(entry) -> str:
    shape, dtype, device = entry
    return f"{tuple(shape)} {str(dtype).removeprefix('torch.')} on {device}"


class CapturedCall:
    """A function of tensors run in `mode` at the input signature of its first (warm-up) call,
    outputs cloned out of graph memory. `what` names it in errors (raised as `error`);
    `compiled(mode)` makes its torch.compile form (default: torch.compile of the whole
    function)."""

    def __init__(
        self,
        function: Callable,
        mode: str,
        what: str,
        compiled=None,
        error: type[CompiledCallError] = CompiledCallError,
    ):
        check_mode(mode)
        self.function, self.mode, self.what, self.error = function, mode, what, error
        self.compiled = compiled or functools.partial(torch_compile, function)
        self.names: tuple[str, ...] | None = None
        self.signature: tuple | None = None
        self._run: Callable | None = None
        self.warmup_s: float | None = None

    def warm_up(self, names: Sequence[str], inputs: Sequence[torch.Tensor]) -> float:
        """Compile / capture at these inputs' signature; the seconds it took (CUDA synced)."""
        device = inputs[-1].device
        synchronise(device)
        start = time.perf_counter()
        self.names, self.signature = tuple(names), _signature(inputs)
        if self.mode == "cudagraphs":
            self._run = CudaGraph(self.function, inputs, error=self.error)
            self._run(*inputs)
        else:
            if self.mode == "uncompiled":
                self._run = self.function
            else:
                self._run = self.compiled(self.mode)
            for _ in range(WARMUP_CALLS if self.mode != "uncompiled" else 1):
                self._call(inputs, stance="default")
        synchronise(device)
        self.warmup_s = time.perf_counter() - start
        return self.warmup_s

    def _call(self, inputs, *, stance: str):
        if self.mode in TORCH_COMPILE_MODES:
            torch.compiler.cudagraph_mark_step_begin()  # outputs of the last call are cloned
            with torch.compiler.set_stance(stance):
                return self._run(*inputs)
        return self._run(*inputs)

    def check(self, inputs: Sequence[torch.Tensor]) -> None:
        if self.signature is None:
            raise RuntimeError(f"{self.what} was never warmed up")
        signature = _signature(inputs)
        if signature == self.signature:
            return
        if len(signature) != len(self.signature):
            raise self.error(
                f"{self.what} was compiled (mode {self.mode!r}) for {len(self.signature)} input "
                f"tensors ({', '.join(self.names)}); this call has {len(signature)}"
            )
        for name, expected, got in zip(self.names, self.signature, signature, strict=True):
            if expected != got:
                raise self.error(
                    f"{self.what} was compiled (mode {self.mode!r}) for {name} "
                    f"{_describe(expected)}; this call has {_describe(got)}. A compiled call "
                    "runs only at the shapes it was captured at, and recompiling per call would "
                    "take seconds to minutes: build the policy again for the new shapes, or "
                    "use compile mode 'none'"
                )

    def __call__(self, inputs: Sequence[torch.Tensor]):
        self.check(inputs)
        try:
            outputs = self._call(inputs, stance="fail_on_recompile")
        except RuntimeError as error:
            if "fail_on_recompile" in str(error) or "Recompil" in str(error):
                raise self.error(
                    f"{self.what} would recompile (mode {self.mode!r}): a setting it was "
                    f"compiled with changed (attention kernel, dtype, train or grad mode): {error}"
                ) from None
            raise
        if self.mode == "uncompiled":
            return outputs
        return tuple(x.clone() for x in outputs)


__all__ = [
    "COMPILE_MODES",
    "STATIC_MODES",
    "TORCH_COMPILE_MODES",
    "CapturedCall",
    "CompiledCallError",
    "CudaGraph",
    "check_mode",
    "synchronise",
    "torch_compile",
]
