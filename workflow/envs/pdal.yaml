# Conda environment (snakemake --sdm conda) of the reproject rule when the config asks for the
# PDAL writer (reprojection.engine: pdal; cubeseg.io.lasout). The default engine ("auto" =
# laspy + lazrs) runs reproject in workflow/envs/cubeseg.yaml instead. The PDAL engine also
# needs PDAL's filters.python stage (the PDAL Python plugins); if `pdal --drivers` does not
# list it, add the pdal-plugins package.
# cubeseg itself is installed by pdal.post-deploy.sh (pip --no-deps, from the
# folder in CUBESEG_SOURCE, which the Snakefile sets to its own checkout), so that the
# environment works from any working directory, --conda-prefix or module use. The ranges
# are pyproject.toml's (tests/test_envs.py compares them).
channels:
  - conda-forge
  - nodefaults
dependencies:
  - python >=3.11
  # builds cubeseg's C kernels (cubeseg/kernels/_points.c) in pdal.post-deploy.sh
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
  - pdal >=2.6
  - python-pdal >=3.4
  - pip:
      - pye57>=0.4.3
      - cloth-simulation-filter>=1.1.5
