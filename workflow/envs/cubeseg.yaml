# Conda environment for every cubeseg rule (snakemake --sdm conda). The library itself is
# installed from this checkout; the pinned ranges match pyproject.toml.
channels:
  - conda-forge
  - nodefaults
dependencies:
  - python =3.11
  - c-compiler  # builds cubeseg's C kernels (cubeseg/kernels/_points.c) at `pip install -e ../..`
  - numpy >=1.26
  - pandas >=2.1
  - pyarrow >=15
  - zarr >=3,<4
  - laspy >=2.5
  - lazrs-python
  - numba >=0.60
  - scipy >=1.11
  - pillow >=10
  - matplotlib-base >=3.8
  - pyyaml >=6
  - pytorch >=2.2
  - torchvision >=0.17
  - segmentation-models-pytorch >=0.3.4
  - pip
  - pip:
      - pye57>=0.4
      - cloth-simulation-filter>=1.1.5
      - -e ../..
