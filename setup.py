"""Build of the native parts: the fused sampler (cddm/model/_fused.cpp), the
students' training trunk (cddm/model/_trunk.cpp) and the training dropout masks
(cddm/model/_dropout.cpp); everything else is in pyproject.toml. All are optional:
where no C++ compiler is found the install goes on without them, the service serves
with the PyTorch sampler (cddm.model.fused.available() is False) and training uses
torch's layers and dropout (cddm.model.trunk.available(), cddm.model.dropout.available()
are False)."""

from setuptools import Extension, setup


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


def lanes(name: str) -> Extension:
    """A kernel on _lanes.h's SIMD lanes: -fno-math-errno lets sqrt vectorise (no
    -ffast-math: results must stay IEEE fp32); -fopenmp because work split over threads
    runs on torch's OpenMP threads (on_workers in _lanes.h: imported after torch, the
    extension shares its libgomp)."""
    return native(
        name,
        "-fno-math-errno",
        "-fopenmp",
        depends=("cddm/model/_lanes.h",),
        link=("-fopenmp",),
    )


setup(ext_modules=[lanes("_fused"), lanes("_trunk"), native("_dropout")])
