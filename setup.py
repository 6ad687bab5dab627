"""Build of the native parts: the fused sampler (cddm/model/_fused.cpp), the
students' training trunk (cddm/model/_trunk.cpp) and the training dropout masks
(cddm/model/_dropout.cpp); everything else is in pyproject.toml. All are optional:
where no C++ compiler is found the install goes on without them, the service serves
with the PyTorch sampler (cddm.model.fused.available() is False) and training uses
torch's layers and dropout (cddm.model.trunk.available(), cddm.model.dropout.available()
are False)."""

from setuptools import Extension, setup


def native(name: str, *flags: str, depends: tuple[str, ...] = ()) -> Extension:
    """cddm/model/<name>.cpp as the optional extension cddm.model.<name>: -O3, C++17."""
    return Extension(
        f"cddm.model.{name}",
        sources=[f"cddm/model/{name}.cpp"],
        depends=list(depends),
        language="c++",
        extra_compile_args=["-O3", "-std=c++17", *flags, "-Wno-psabi"],
        optional=True,
    )


# -fno-math-errno lets sqrt vectorise; no -ffast-math (results must stay IEEE fp32).
setup(
    ext_modules=[
        native("_fused", "-fno-math-errno", depends=("cddm/model/_lanes.h",)),
        native("_trunk", "-fno-math-errno", depends=("cddm/model/_lanes.h",)),
        native("_dropout"),
    ]
)
