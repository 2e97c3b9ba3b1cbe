"""setuptools' build_py with the version stamped into the wheel (an installed wheel has no git to ask)."""

from pathlib import Path

from setuptools.command.build_py import build_py


class StampedBuildPy(build_py):
    def run(self):
        super().run()
        if self.editable_mode:  # an editable install runs from the checkout and asks its git
            return
        import service
        from service._version import STAMP_MODULE

        target = Path(self.build_lib) / "service" / f"{STAMP_MODULE}.py"
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(f'"""Written by the build (build_stamp.py)."""\nVERSION = {service.__version__!r}\n')
