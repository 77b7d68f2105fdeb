# Pinned environment for `snakemake --sdm conda` (every rule declares it). It holds the dependencies;
# the kinesync library itself comes from this checkout (the workflow puts its src/ on PYTHONPATH for jobs).
channels:
  - conda-forge
  - nodefaults
dependencies:
  - python=3.11
  - numpy=2.4
  - scipy=1.17
  - pandas=3.1
  - pyarrow=26.0
  - pyyaml=6.0
  - jsonschema=4.26
  - matplotlib-base=3.11
  - pip
  - pip:
      - opencv-python-headless==5.1.0.95
      - ezc3d==1.7.2
