"""Exceptions the library raises; drivers turn them into one clear line."""


class MiniappError(Exception):
    """Base class: the message is meant for the user, as it is."""


class AgreedError(MiniappError):
    """Raised on every rank at once (pipeline.agree: the first failing
    rank's message), so a driver may report it from the root alone."""


class SceneError(MiniappError):
    """A scene file (or a --set override) is invalid."""


class InputError(MiniappError):
    """A volume file cannot be read as asked."""


class DeviceError(MiniappError):
    """No usable OpenCL device, or a device-side failure."""


class DecompositionError(MiniappError):
    """The volume cannot be split into the requested blocks."""


class OutputError(MiniappError, ValueError):
    """An output or timings path that cannot be written as asked (checked
    before the run, so that no render is lost to it)."""


def report_extra(module: str) -> None:
    """`module` of the `report` extra (matplotlib, scikit-image) is importable,
    else one MiniappError that says how to install it (it was a traceback)."""
    import importlib.util
    top = module.split(".")[0]
    if importlib.util.find_spec(top) is None:
        package = {"skimage": "scikit-image"}.get(top, top)
        raise MiniappError(f"{package} is not installed: miniapp-accuracy's metrics and the "
                           f"figures of miniapp-accuracy, miniapp-report and miniapp-sweep "
                           f"--model need the report extra (pip install -e '.[report]')")
