# Conda environment (snakemake --sdm conda) of every rule that needs neither PyTorch nor
# numba: spherical, cubemap, ground, dataset, the colour baseline, reproject (its default
# laspy engine), evaluate, the inventory, the report's figures and tables, and the 3DFin
# peer's wrapper (3DFin itself runs in its own environment, docs/threedfin.md).
# cubeseg itself is installed by cubeseg.post-deploy.sh (pip --no-deps, from the
# folder in CUBESEG_SOURCE, which the Snakefile sets to its own checkout), so that the
# environment works from any working directory, --conda-prefix or module use. The ranges
# are pyproject.toml's (tests/test_envs.py compares them).
channels:
  - conda-forge
  - nodefaults
dependencies:
  - python >=3.11
  # builds cubeseg's C kernels (cubeseg/kernels/_points.c) in cubeseg.post-deploy.sh
  - c-compiler
  - setuptools >=77
  - pip
  - numpy >=1.26
  - pandas >=2.1
  - pyarrow >=17
  - zarr >=3.1,<4
  - laspy >=2.6.1
  - lazrs-python
  - scipy >=1.11
  - pillow >=10
  - matplotlib-base >=3.8
  - pip:
      - pye57>=0.4.3
      - cloth-simulation-filter>=1.1.5
