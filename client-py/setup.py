"""Builds generate the protobuf/gRPC modules from ../proto before packaging them."""

import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

sys.path.insert(0, str(Path(__file__).resolve().parent))
from generate_stubs import generate


class BuildWithStubs(build_py):
    def run(self):
        generate()
        super().run()


setup(cmdclass={"build_py": BuildWithStubs})
