"""The package build generates the protobuf/gRPC modules from the proto before setuptools looks
for packages, so that egg_info, sdist, wheel and editable builds all find `sdvt_client._proto`
in a fresh clone. The proto is the repository's `proto/` in a checkout, or the copy an sdist
carries (added to the release tree below), so that a wheel builds from the sdist alone."""

import shutil
import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.sdist import sdist

sys.path.insert(0, str(Path(__file__).resolve().parent))
from generate_stubs import PROTO_FILE, default_proto_root, generate

generate()


class SdistWithProto(sdist):
    """The sdist carries the proto it was generated from, at proto/<PROTO_FILE>."""

    def make_release_tree(self, base_dir, files):
        super().make_release_tree(base_dir, files)
        target = Path(base_dir) / "proto" / PROTO_FILE
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(default_proto_root() / PROTO_FILE, target)


setup(cmdclass={"sdist": SdistWithProto})
