"""pinspect device service: bundle + camera frame -> pose correction + pin verdict -> Modbus."""

# The one version source: pyproject.toml reads it ([tool.setuptools.dynamic]), both CLIs print it, the build
# writes it into every bundle.  It names the commit (``0.2.0+g<commit>``, ``.dirty`` with uncommitted changes
# to the code), so bundles from different algorithms can be told apart; an installed wheel has no git and
# reads the version stamped into it at build time (``service/_stamped_version.py``, see build_stamp.py).
BASE_VERSION = "0.2.0"


def __getattr__(name: str):
    if name == "__version__":
        global __version__
        from service._version import current

        __version__ = current(BASE_VERSION)
        return __version__
    raise AttributeError(f"module 'service' has no attribute {name!r}")
