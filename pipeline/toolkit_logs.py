"""Route VTK and ITK messages into Python logging, and turn VTK errors into exceptions.

VTK and ITK report many problems only by printing to stderr (a missing DICOM
slice, a filter that failed on empty input). Here both are redirected into the
``headmodel.vtk`` and ``headmodel.itk`` loggers, so they land in the run's
``log.txt`` and in the stage's provenance warnings, and :func:`vtk_errors_raise`
turns VTK error events inside a block into a :class:`~pipeline.errors.ToolkitError`
(as pyvista's ``VtkErrorCatcher`` does).
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Iterator

from pipeline.errors import ToolkitError

__all__ = ["install_toolkit_log_routing", "vtk_errors_raise"]

_vtk_log = logging.getLogger("headmodel.vtk")
_itk_log = logging.getLogger("headmodel.itk")

_installed = False
_lock = threading.Lock()
_sink_lock = threading.Lock()  # VTK may report from several worker threads at once
_keepalive: list[object] = []  # the toolkits hold raw pointers to these observers
_window: list[object] = []  # our VTK output window (one, once installed)
_error_sinks: list[list[str]] = []  # stacks of open vtk_errors_raise blocks


def _clean(msg: str) -> str:
    return " ".join(msg.split())


class _VtkObserver:
    def __init__(self, level: int):
        self.CallDataType = "string0"  # tells VTK to pass the message text
        self.level = level

    def __call__(self, _obj: object, _event: str, message: str) -> None:
        text = _clean(message)
        _vtk_log.log(self.level, "%s", text)
        if self.level >= logging.ERROR:
            with _sink_lock:
                for sink in _error_sinks:
                    sink.append(text)


def _install_vtk() -> None:
    from vtkmodules.vtkCommonCore import vtkLogger, vtkOutputWindow

    # loguru-based vtkLogger prints to stderr independently of the output window.
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)
    # A plain window that displays nothing: its events carry the text to us. (A
    # vtkStringOutputWindow would buffer every message in one unsynchronised stream,
    # which filters running in parallel threads corrupt.)
    window = vtkOutputWindow()
    window.SetDisplayModeToNever()
    vtkOutputWindow.SetInstance(window)
    err = _VtkObserver(logging.ERROR)
    warn = _VtkObserver(logging.WARNING)
    window.AddObserver("ErrorEvent", err)
    window.AddObserver("WarningEvent", warn)
    _keepalive.extend([window, err, warn])
    _window.append(window)


def _install_itk() -> None:
    import SimpleITK as sitk

    class _ItkLogger(sitk.LoggerBase):
        def DisplayText(self, t: str) -> None:  # noqa: N802 (ITK API name)
            _itk_log.info("%s", _clean(t))

        def DisplayErrorText(self, t: str) -> None:  # noqa: N802
            _itk_log.error("%s", _clean(t))

        def DisplayWarningText(self, t: str) -> None:  # noqa: N802
            _itk_log.warning("%s", _clean(t))

        def DisplayGenericOutputText(self, t: str) -> None:  # noqa: N802
            _itk_log.info("%s", _clean(t))

        def DisplayDebugText(self, t: str) -> None:  # noqa: N802
            _itk_log.debug("%s", _clean(t))

    logger = _ItkLogger()
    logger.SetAsGlobalITKLogger()
    _keepalive.append(logger)


def _vtk_window_is_ours() -> bool:
    from vtkmodules.vtkCommonCore import vtkOutputWindow

    current, ours = vtkOutputWindow.GetInstance(), _window[0]
    return current is not None and current.GetAddressAsString("vtkObject") == ours.GetAddressAsString("vtkObject")


def install_toolkit_log_routing() -> None:
    """Redirect VTK and ITK output into Python logging (idempotent, process-wide).

    VTK's messages go to the ``headmodel.vtk`` logger, ITK's to ``headmodel.itk``.
    Another library may put its own VTK output window in ours' place (``import pyvista`` does, and then
    logs VTK's errors to the root logger: they would not raise in :func:`vtk_errors_raise`); ours is put
    back, here and so at every :func:`vtk_errors_raise`.
    """
    global _installed
    with _lock:
        if _installed:
            if not _vtk_window_is_ours():
                from vtkmodules.vtkCommonCore import vtkOutputWindow

                vtkOutputWindow.SetInstance(_window[0])
                _vtk_log.debug("another library had replaced VTK's output window: ours is back")
            return
        _install_vtk()
        _install_itk()
        _installed = True


@contextlib.contextmanager
def vtk_errors_raise(what: str = "VTK") -> Iterator[None]:
    """Raise :class:`~pipeline.errors.ToolkitError` if VTK reports an error inside the block.

    The error is raised when the block ends, with every message reported in it; an exception raised
    by the block itself passes through unchanged.

    Parameters
    ----------
    what : str, optional
        A short description of the operation, used in the message (``VTK (<what>)``).

    Yields
    ------
    None

    Raises
    ------
    ToolkitError
        When VTK reported at least one error in the block.

    Examples
    --------
    >>> with vtk_errors_raise("read PLY"):  # doctest: +SKIP
    ...     reader.Update()
    """
    install_toolkit_log_routing()
    sink: list[str] = []
    with _sink_lock:
        _error_sinks.append(sink)
    try:
        yield
    finally:
        with _sink_lock:
            _error_sinks.remove(sink)
    if sink:
        raise ToolkitError(f"VTK ({what})", sink)
