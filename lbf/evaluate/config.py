"""EvaluateConfig: every option of ``lbf evaluate``, a command-line flag and a field of REPORT/config.json."""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Optional

from lbf.errors import UsageError

DEFAULT_METHODS = ("lbf", "lbf-select", "nfor", "rdfc", "rpf", "rhf", "sure", "lwr", "amld", "gem", "nlm", "oidn",
                   "noisy")


class EvaluateConfigError(UsageError, ValueError):
    """An option of ``lbf evaluate`` out of range (one line, exit 2)."""


#: Allowed row names of --models entries.
_MODEL_NAME = re.compile(r"[A-Za-z0-9_.+-]+")

#: Pseudo-method name of the equal-time row (noisy input at a higher spp).
EQUAL_TIME = "equal_time"
#: Denoisers of a --sampling comparison when --methods is not given.
SAMPLING_METHODS = ("lbf", "sure", "oidn")


@dataclass(frozen=True)
class EvaluateConfig:
    data: str = field(default="", metadata={"help": "dataset folder (with manifest.json) to evaluate"})
    out: str = field(default="", metadata={"help": "report folder: results.csv, report.html, figures/, outputs/"})
    methods: tuple[str, ...] = field(default=DEFAULT_METHODS, metadata={
        "help": "methods of the lbf.methods registry to run, in table order"})
    spp: tuple[int, ...] = field(default=(4, 8, 16, 32), metadata={
        "help": "spp levels to evaluate (levels a scene lacks are skipped with a warning)"})
    border: int = field(default=8, metadata={"help": "pixels cropped on every side before every metric"})
    scenes: Optional[tuple[str, ...]] = field(default=None, metadata={
        "help": "scene ids to evaluate (None: every scene of the manifest)"})
    model: Optional[str] = field(default=None, metadata={
        "help": "ONNX model for the 'lbf' and 'lbf-select' methods (passed to them as the 'model' option)"})
    models: tuple[str, ...] = field(default=(), metadata={
        "help": "extra rows NAME=MODEL.onnx (e.g. ablations): each runs the 'lbf' method with that model file, "
                "under the method name NAME (after --methods in the tables)"})
    equal_time: bool = field(default=True, metadata={
        "help": "add the 'equal_time' row: the noisy input at the spp the peer method's time would buy"})
    equal_time_peer: str = field(default="lbf", metadata={
        "help": "method whose wall time defines the equal-time budget"})
    warmup: bool = field(default=True, metadata={
        "help": "run each method once on a small crop before timing (keeps JIT compilation out of the times)"})
    retry_failed: bool = field(default=True, metadata={
        "help": "on a rerun, run rows that failed before again (finished rows are always kept)"})
    compare_spp: Optional[tuple[int, ...]] = field(default=None, metadata={
        "help": "spp levels shown in the image comparisons of report.html (None: all evaluated)"})
    progress: bool = field(default=True, metadata={"help": "show a progress bar on stderr"})
    ray_address: str = field(default="", metadata={
        "help": "run the method rows as tasks on the Ray cluster at this address (host:port or 'auto'); inputs "
                "are sent from here and outputs written here, no shared filesystem needed (docs/cluster.md)"})

    sampling: Optional[tuple[str, ...]] = field(default=None, metadata={
        "help": "compare these sampling strategies (uniform, threshold, lbf, sure, ... see docs/adaptive.md) at "
                "equal budget and equal time: render every scene of --xml or --data with each strategy at every "
                "--spp mean budget into OUT/inputs (needs Mitsuba), then evaluate --methods (default lbf sure "
                "oidn) on them; report.html gets a sampling section"})
    xml: Optional[tuple[str, ...]] = field(default=None, metadata={
        "help": "with --sampling: the Mitsuba XML scene files to render (instead of --data)"})
    initial_spp: int = field(default=4, metadata={"help": "with --sampling: uniform first pass of the adaptive strategies"})
    iterations: int = field(default=1, metadata={"help": "with --sampling: adaptive rounds after the first pass"})
    ref_spp: int = field(default=1024, metadata={
        "help": "with --sampling --xml: samples per pixel of the rendered references (a --data set's are reused)"})
    res: Optional[tuple[int, ...]] = field(default=None, metadata={
        "help": "with --sampling --xml: render at --res W H instead of the scene film's resolution"})
    render_seed: int = field(default=7, metadata={"help": "with --sampling: seed of the noisy renders"})

    def __post_init__(self) -> None:
        self._check_sampling()
        if self.border < 0:
            raise EvaluateConfigError(f"border must be >= 0, got {self.border}")
        if not self.methods:
            raise EvaluateConfigError("no methods given")
        if len(set(self.methods)) != len(self.methods):
            raise EvaluateConfigError(f"methods listed twice: {' '.join(self.methods)}")
        if EQUAL_TIME in self.methods:
            raise EvaluateConfigError(f"{EQUAL_TIME!r} is not a method; it is added by --equal-time")
        if not self.spp or any(s < 2 or s % 2 for s in self.spp):
            raise EvaluateConfigError(f"spp levels must be even integers >= 2, got {self.spp}")
        self.named_models()  # checks the NAME=PATH entries

    def model_file(self, name: str) -> str | None:
        """The model file row ``name`` is given: its --models path, --model for 'lbf' and 'lbf-select', else None
        (for those two the shipped default then)."""
        from lbf.methods import MODEL_METHODS

        if name in MODEL_METHODS:
            return self.model or None
        return self.named_models().get(name)

    def named_models(self) -> dict[str, str]:
        """``--models`` as {row name: model path}, in the given order (EvaluateConfigError on a bad entry)."""
        from lbf.methods import METHODS

        out: dict[str, str] = {}
        for entry in self.models:
            name, sep, path = entry.partition("=")
            if not sep or not path or not _MODEL_NAME.fullmatch(name):
                raise EvaluateConfigError(f"--models {entry!r}: expected NAME=MODEL.onnx, NAME of letters, digits, "
                                          "'_', '-', '.' and '+'")
            if name in METHODS or name == EQUAL_TIME or name in out:
                what = "a method name" if name in METHODS else "taken"
                raise EvaluateConfigError(f"--models {entry!r}: the name {name!r} is {what}; choose another")
            out[name] = path
        return out


    def _check_sampling(self) -> None:
        if self.sampling is None:
            for name in ("xml", "res"):
                if getattr(self, name) is not None:
                    raise EvaluateConfigError(f"--{name} needs --sampling")
            return
        if not self.sampling:
            raise EvaluateConfigError("--sampling needs at least one strategy")
        if bool(self.xml) == bool(self.data):
            raise EvaluateConfigError("--sampling needs exactly one of --xml SCENE.xml... or --data DATASET")
        if self.res is not None and (len(self.res) != 2 or min(self.res) < 1):
            raise EvaluateConfigError(f"--res takes a width and a height >= 1, got {' '.join(map(str, self.res))}")
        if self.ref_spp < 2:
            raise EvaluateConfigError(f"--ref-spp {self.ref_spp}: must be >= 2")
        from lbf import sampling

        for name in self.sampling:
            sampling.check_strategy(name)  # UsageError: unknown strategy, or a method without an estimate
        for budget in self.spp:
            try:
                sampling.check_adaptive_budget(int(budget), int(self.initial_spp), int(self.iterations))
            except UsageError as exc:
                raise EvaluateConfigError(f"--sampling: {exc}") from None


#: Fields whose change makes cached rows of a report folder incomparable.
RESULT_DEFINING_FIELDS = ("data", "border", "model")
