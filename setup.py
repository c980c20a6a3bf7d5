"""Ships the `.pth` startup hook that registers `VLAPro/...` ids when gymnasium is imported.

Everything else is in pyproject.toml; this file only adds the hook to the wheel's root. The
hook's one line lives in the repo as `vlapro_envs/autoregister_pth.txt` (a site-packages path
configuration file, plain text: the `.pth` name is given only in the wheel, where Python's
`site` module needs it).
"""

import os

from setuptools import setup
from setuptools.command.build_py import build_py

PTH = "vlapro_envs_autoregister.pth"
SOURCE = os.path.join("vlapro_envs", "autoregister_pth.txt")


class BuildPyWithPth(build_py):
    def run(self) -> None:
        super().run()
        here = os.path.dirname(os.path.abspath(__file__))
        self.copy_file(os.path.join(here, SOURCE), os.path.join(self.build_lib, PTH))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return [*super().get_outputs(include_bytecode), os.path.join(self.build_lib, PTH)]


setup(cmdclass={"build_py": BuildPyWithPth})
