"""Packaging hook: a built wheel carries the repository's top-level ``conf/`` as ``torchrl_ctfde/conf``.

``conf/`` is the one source of the hydra configs; a source checkout (and an editable install)
reads it in place, an installed wheel reads the copy made here at build time.
"""
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildPyWithConf(build_py):
    def run(self):
        super().run()
        if not getattr(self, "editable_mode", False):
            target = Path(self.build_lib) / "torchrl_ctfde" / "conf"
            shutil.copytree(Path(__file__).resolve().parent / "conf", target, dirs_exist_ok=True)


setup(cmdclass={"build_py": BuildPyWithConf})
