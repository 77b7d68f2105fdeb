# Pinned environment for `snakemake --sdm conda` (the rules declare it). The kinesync library itself is
# installed from this checkout by the pip line below (path relative to this file).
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
  - pip
  - pip:
      - opencv-python-headless==5.1.0.95
      - -e ..
