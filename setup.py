"""Build of the native parts: the fused sampler (cddm/model/_fused.cpp) and the
training dropout masks (cddm/model/_dropout.cpp); everything else is in
pyproject.toml. Both are optional: where no C++ compiler is found the install goes
on without them, the service serves with the PyTorch sampler
(cddm.model.fused.available() is False) and training uses torch's dropout
(cddm.model.dropout.available() is False)."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "cddm.model._fused",
            sources=["cddm/model/_fused.cpp"],
            language="c++",
            # -fno-math-errno lets sqrt vectorise; no -ffast-math (results must stay IEEE fp32).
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
