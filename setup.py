"""Build of the native fused sampler (cddm/model/_fused.cpp); everything else is in
pyproject.toml. The extension is optional: where no C++ compiler is found the
install goes on without it and the service serves with the PyTorch sampler
(cddm.model.fused.available() is False)."""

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
        )
    ]
)
