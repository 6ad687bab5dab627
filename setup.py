"""Build of the native parts: the fused sampler (cddm/model/_fused.cpp), the
students' training trunk (cddm/model/_trunk.cpp) and the training dropout masks
(cddm/model/_dropout.cpp); everything else is in pyproject.toml. All are optional:
where no C++ compiler is found the install goes on without them, the service serves
with the PyTorch sampler (cddm.model.fused.available() is False) and training uses
torch's layers and dropout (cddm.model.trunk.available(), cddm.model.dropout.available()
are False)."""

import os
import tempfile

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext
from setuptools.errors import CompileError, LinkError

OPENMP = "-fopenmp"


def native(
    name: str, *flags: str, depends: tuple[str, ...] = (), link: tuple[str, ...] = ()
) -> Extension:
    """cddm/model/<name>.cpp as the optional extension cddm.model.<name>: -O3, C++17."""
    return Extension(
        f"cddm.model.{name}",
        sources=[f"cddm/model/{name}.cpp"],
        depends=list(depends),
        language="c++",
        extra_compile_args=["-O3", "-std=c++17", *flags, "-Wno-psabi"],
        extra_link_args=list(link),
        optional=True,
    )


class BuildExt(build_ext):
    """Drops -fopenmp where the compiler cannot build and link with it (a clang without
    libomp, say): the kernels then run their workers one after another, with the same
    results, instead of the whole optional extension failing to build."""

    def build_extensions(self) -> None:
        if not self._links_openmp():
            print("setup.py: the C++ compiler has no OpenMP; native kernels use one thread")
            for ext in self.extensions:
                ext.extra_compile_args = [a for a in ext.extra_compile_args if a != OPENMP]
                ext.extra_link_args = [a for a in ext.extra_link_args if a != OPENMP]
        super().build_extensions()

    def _links_openmp(self) -> bool:
        with tempfile.TemporaryDirectory() as tmp:
            src = os.path.join(tmp, "omp.c")
            with open(src, "w") as f:
                f.write("#include <omp.h>\nint main(void) { return omp_get_max_threads() < 1; }\n")
            try:
                objs = self.compiler.compile([src], output_dir=tmp, extra_postargs=[OPENMP])
                self.compiler.link_executable(objs, "omp", output_dir=tmp, extra_postargs=[OPENMP])
            except (CompileError, LinkError):
                return False
        return True


def lanes(name: str) -> Extension:
    """A kernel on _lanes.h's SIMD lanes: -fno-math-errno lets sqrt vectorise (no
    -ffast-math: results must stay IEEE fp32); -fopenmp because work split over threads
    runs on torch's OpenMP threads (on_workers in _lanes.h: imported after torch, the
    extension shares its libgomp)."""
    return native(name, "-fno-math-errno", OPENMP, depends=("cddm/model/_lanes.h",), link=(OPENMP,))


setup(
    ext_modules=[lanes("_fused"), lanes("_trunk"), native("_dropout")],
    cmdclass={"build_ext": BuildExt},
)
