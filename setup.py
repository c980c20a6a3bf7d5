"""Ships the `.pth` startup hook that registers `VLAPro/...` ids when gymnasium is imported.

It goes into the wheel's root, and into the editable wheel of `pip install -e .` as well, so a
contributor's checkout registers the ids (and SubprocVecEnv workers find them) like a user's
install does. Everything else is in pyproject.toml; this file only adds the hook to the wheel's root. The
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
        if getattr(self, "editable_mode", False):
            # `pip install -e .`: setuptools' editable wheel takes only what lies in the unpacked
            # wheel (install_lib), not build_lib; without this an editable install never registers.
            root = self.get_finalized_command("install").install_lib
            self.copy_file(os.path.join(here, SOURCE), os.path.join(root, PTH))
        else:
            self.copy_file(os.path.join(here, SOURCE), os.path.join(self.build_lib, PTH))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        if getattr(self, "editable_mode", False):
            return super().get_outputs(include_bytecode)
        return [*super().get_outputs(include_bytecode), os.path.join(self.build_lib, PTH)]


setup(cmdclass={"build_py": BuildPyWithPth})
