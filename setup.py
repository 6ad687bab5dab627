"""Build of the native parts: the fused sampler (cddm/model/_fused.cpp), the
students' training trunk (cddm/model/_trunk.cpp) and the training dropout masks
(cddm/model/_dropout.cpp); everything else is in pyproject.toml. All are optional:
where no C++ compiler is found the install goes on without them, the service serves
with the PyTorch sampler (cddm.model.fused.available() is False) and training uses
torch's layers and dropout (cddm.model.trunk.available(), cddm.model.dropout.available()
are False)."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "cddm.model._fused",
            sources=["cddm/model/_fused.cpp"],
            depends=["cddm/model/_lanes.h"],
            language="c++",
            # -fno-math-errno lets sqrt vectorise; no -ffast-math (results must stay IEEE fp32).
            extra_compile_args=["-O3", "-std=c++17", "-fno-math-errno", "-Wno-psabi"],
            optional=True,
        ),
        Extension(
            "cddm.model._trunk",
            sources=["cddm/model/_trunk.cpp"],
            depends=["cddm/model/_lanes.h"],
            language="c++",
            extra_compile_args=["-O3", "-std=c++17", "-fno-math-errno", "-Wno-psabi"],
            optional=True,
        ),
        Extension(
            "cddm.model._dropout",
            sources=["cddm/model/_dropout.cpp"],
            language="c++",
            extra_compile_args=["-O3", "-std=c++17", "-Wno-psabi"],
            optional=True,
        ),
    ]
)
