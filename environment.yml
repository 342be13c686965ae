# Conda environment for poclab: the same packages as pyproject.toml (dependencies + the `dev` extra), loosely bounded.
# tests/test_environment.py keeps the two files in step.
#   conda env create -f environment.yml && conda activate poclab
name: poclab
channels:
  - conda-forge
dependencies:
  - python>=3.10
  - pip
  - numpy>=1.24
  - scipy>=1.10
  - pytorch>=2.1
  - trimesh>=4.0
  - scikit-image>=0.21
  - tqdm>=4.60
  - matplotlib>=3.7
  - ipywidgets>=8.0
  - pythreejs>=2.4
  - jupyterlab>=4.0
  - pytest>=7.4
  - pytest-xdist>=3.3
  - nbval>=0.11
  - hypothesis>=6.80
  - pyyaml>=6.0
  - rtree>=1.0
  - playwright>=1.40
  - pyvista>=0.42
  - onnxruntime>=1.20
  - onnx>=1.17
  - onnxscript>=0.5
  - tomli>=2.0
  - pip:
      # Not (or not reliably) on conda-forge under these names; pip takes the wheels.
      - libigl>=2.5
      - fcpw>=1.2
      - manifold3d>=3.5.4,<4  # the procedural shapes are its output; see pyproject.toml
      - pymeshlab>=2022.2
      - -e .
