# Conda environment of the reproject rule (snakemake --sdm conda), for users who want the
# optional PDAL engine of cubeseg.io.lasout (reprojection engine "pdal"). The default engine
# ("auto" = laspy + lazrs) needs none of the PDAL packages; everything else matches
# workflow/envs/cubeseg.yaml, so that `pip install -e ../..` finds cubeseg's dependencies
# here instead of fetching them from PyPI.
# The PDAL engine also needs PDAL's filters.python stage (the PDAL Python plugins); if
# `pdal --drivers` does not list it, add the pdal-plugins package.
channels:
  - conda-forge
  - nodefaults
dependencies:
  - python =3.11
  - pdal >=2.6
  - python-pdal >=3.4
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
