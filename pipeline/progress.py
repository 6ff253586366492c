"""Progress reporting for runs: a spinner on a terminal, plain lines otherwise (with a line every
:data:`HEARTBEAT_S` seconds while a long stage runs, so that a log or a CI console shows the run is
alive), nothing with ``--quiet``, JSON lines with ``--json``.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from typing import Any, Literal, TextIO

__all__ = ["Progress"]

Mode = Literal["auto", "tty", "plain", "quiet", "json"]
_FRAMES = "⠋⠙⠹⠸⠼⠴⠦⠧⠇⠏"
#: seconds between "still running" lines when the output is not a terminal
HEARTBEAT_S = 10.0


class Progress:
    """Receives run events and shows them.

    Parameters
    ----------
    mode : {'auto', 'tty', 'plain', 'quiet', 'json'}, optional
        ``auto`` picks ``tty`` (a spinner) when ``stream`` is a terminal, else ``plain`` (lines, with a
        heartbeat line every :data:`HEARTBEAT_S` s); ``quiet`` shows nothing; ``json`` writes one JSON
        object per event to ``json_stream``.
    stream : TextIO, optional
        Where human-readable progress goes (stderr by default, so that
        ``--json`` output on stdout stays machine-readable).
    json_stream : TextIO, optional
        Where ``json`` mode writes its events (stdout by default).
    """

    def __init__(self, mode: Mode = "auto", stream: TextIO | None = None, json_stream: TextIO | None = None):
        self.stream = stream or sys.stderr
        self.json_stream = json_stream or sys.stdout
        if mode == "auto":
            mode = "tty" if getattr(self.stream, "isatty", lambda: False)() else "plain"
        self.mode = mode
        self._spin: threading.Thread | None = None
        self._stop = threading.Event()
        self._label = ""
        self._t0 = 0.0

    def _emit_json(self, event: str, **data: Any) -> None:
        self.json_stream.write(json.dumps({"event": event, **data}, default=str) + "\n")
        self.json_stream.flush()

    def _print(self, text: str) -> None:
        self.stream.write(text + "\n")
        self.stream.flush()

    def _spinner(self) -> None:
        i = 0
        while not self._stop.wait(0.1):
            el = time.perf_counter() - self._t0
            self.stream.write(f"\r{_FRAMES[i % len(_FRAMES)]} {self._label} {el:5.1f} s")
            self.stream.flush()
            i += 1

    def _heartbeat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            self._print(f"{self._label} still running ({time.perf_counter() - self._t0:.0f} s)")

    # ----------------------------------------------------------------- events
    def planned(self, route: str, n_steps: int, output: str) -> None:
        """The run is planned: show its route, number of steps and output folder.

        Parameters
        ----------
        route : str
            The chosen route (``ct``).
        n_steps : int
            How many stages the plan runs.
        output : str
            The run folder, as it may be shown (redacted where needed).
        """
        if self.mode == "json":
            self._emit_json("planned", route=route, steps=n_steps, output=output)
        elif self.mode != "quiet":
            self._print(f"headmodel: route '{route}', {n_steps} steps -> {output}")

    def fallback(self, from_route: str, to_route: str, input_label: str, reason: str) -> None:
        """The chosen route's input turned out unusable: the run goes on by another route.

        Parameters
        ----------
        from_route : str
            The route abandoned.
        to_route : str
            The route the run goes on by.
        input_label : str
            The input that is unusable (``inputs.ct``).
        reason : str
            Why it is unusable.
        """
        if self.mode == "json":
            self._emit_json("fallback", from_route=from_route, to_route=to_route, input=input_label, reason=reason)
        elif self.mode != "quiet":
            self._print(
                f"headmodel: FALLBACK: {input_label} is unusable ({reason}); route '{from_route}' abandoned, "
                f"going on by route '{to_route}' (lower accuracy)"
            )

    def stage_start(self, index: int, total: int, stage: str) -> None:
        """A stage starts: remember its label and start time.

        The spinner (``tty``) or the heartbeat (``plain``) starts.

        Parameters
        ----------
        index : int
            The stage's 1-based position in the plan.
        total : int
            The number of stages in the plan.
        stage : str
            The stage's name.
        """
        self._label = f"[{index}/{total}] {stage}"
        self._t0 = time.perf_counter()
        if self.mode == "json":
            self._emit_json("stage_start", index=index, total=total, stage=stage)
        elif self.mode in ("tty", "plain"):
            self._stop.clear()
            target = self._spinner if self.mode == "tty" else self._heartbeat
            self._spin = threading.Thread(target=target, daemon=True)
            self._spin.start()

    def stage_end(self, index: int, total: int, stage: str, seconds: float, cached: bool, ok: bool = True) -> None:
        """A stage ended: stop the spinner or heartbeat and show its outcome and time.

        Parameters
        ----------
        index : int
            The stage's 1-based position in the plan.
        total : int
            The number of stages in the plan.
        stage : str
            The stage's name.
        seconds : float
            Its wall time in s.
        cached : bool
            Whether its result came from the cache (then "cached" is shown instead of the time).
        ok : bool, optional
            False when it failed.
        """
        if self._spin is not None:
            self._stop.set()
            self._spin.join()
            self._spin = None
            if self.mode == "tty":
                self.stream.write("\r\033[K")
        how = "cached" if cached else f"{seconds:.2f} s"
        if self.mode == "json":
            self._emit_json("stage_end", index=index, total=total, stage=stage, seconds=seconds, cached=cached, ok=ok)
        elif self.mode != "quiet":
            mark = "ok" if ok else "FAILED"
            self._print(f"[{index}/{total}] {stage:<22} {mark} ({how})")

    def finished(
        self,
        output: str,
        seconds: float,
        ok: bool,
        message: str = "",
        cached: int = 0,
        stages: int = 0,
        qc: dict[str, Any] | None = None,
    ) -> None:
        """The run's end; the last line names the report, the page to open first.

        Parameters
        ----------
        output : str
            The run folder, as it may be shown.
        seconds : float
            The run's wall time in s.
        ok : bool
            Whether it succeeded (failures are printed by the CLI as one paragraph, so nothing is shown here
            outside ``json`` mode).
        message : str, optional
            The failure's message, for the ``json`` event.
        cached : int, optional
            How many of the stages were served from the cache.
        stages : int, optional
            The number of stages.
        qc : dict, optional
            The model's checks in short (``status``, ``accuracy_class``, ``failed``, ``warned``): a model
            that failed them is named so on the last lines.
        """
        if self.mode == "json":
            self._emit_json("finished", ok=ok, output=output, seconds=seconds, message=message, qc=qc)
        elif self.mode != "quiet" and ok:  # failures are printed by the CLI as one paragraph
            note = f" ({cached} of {stages} stages from the cache)" if cached else ""
            self._print(f"headmodel: done in {seconds:.1f} s{note} -> {output}")
            if qc is not None and qc["status"] == "fail":
                self._print(
                    f"headmodel: the model FAILED its checks ({', '.join(qc['failed'])}): it is written to be "
                    f"inspected, not used; accuracy class {qc['accuracy_class']}"
                )
                self._print(f"headmodel: open {output}/report.html (its checks come first)")
            else:
                if qc is not None and qc["warned"]:
                    self._print(f"headmodel: model checks: {qc['status']} (warned: {', '.join(qc['warned'])})")
                self._print(f"headmodel: open {output}/report.html")
