# The documentation site: `mkdocs serve` (live preview) or `mkdocs build --strict` (what
# tests/test_site.py runs); needs the docs extra: pip install -e ".[docs]"
site_name: rehabgp
site_description: Identification and control of rehabilitation robots with unknown dynamics
docs_dir: docs
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    primary: indigo
hooks:
  - docs/_hooks.py
exclude_docs: |
  _hooks.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            docstring_options:
              # simulate/Simulation take their keywords from one spec (SimulationOptions)
              # through __signature__, which static analysis does not see
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            heading_level: 2
            filters: ["!^_"]
            inherited_members: true
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - Reproduce the paper: tutorials/reproduce.md
      - Your own unknown dynamics and patient: tutorials/own-dynamics.md
      - A musculoskeletal leg (MyoLeg): myoleg.md
      - Unseen exercises, with uncertainty: tutorials/unseen-exercises.md
      - From a recording to a 1 kHz compensator: tutorials/recording-to-compensator.md
      - Compare estimators in a sweep: tutorials/sweep.md
  - How-to guides:
      - Write a component of each kind: components.md
      - Configure safety limits and faults: howto/safety-faults.md
      - Read ROS 2 bags and other recordings: howto/ros-bags.md
      - Recordings in depth: recordings.md
      - Export the compensator for C/C++: howto/export.md
      - The deployable compensator: compensator.md
      - Run on a cluster: howto/cluster.md
      - Tune nu and the gains: howto/tuning.md
  - Reference:
      - Python API:
          - rehabgp: reference/api/rehabgp.md
          - rehabgp.robot: reference/api/robot.md
          - rehabgp.core: reference/api/core.md
          - rehabgp.dynamics: reference/api/dynamics.md
          - rehabgp.estimators: reference/api/estimators.md
          - rehabgp.gp: reference/api/gp.md
          - rehabgp.control: reference/api/control.md
          - rehabgp.sim: reference/api/sim.md
          - rehabgp.signals: reference/api/signals.md
          - rehabgp.safety: reference/api/safety.md
          - rehabgp.faults: reference/api/faults.md
          - rehabgp.emg: reference/api/emg.md
          - rehabgp.recordings: reference/api/recordings.md
          - rehabgp.experiments: reference/api/experiments.md
          - rehabgp.sweep: reference/api/sweep.md
          - rehabgp.cli: reference/api/cli.md
      - Configuration: reference/configuration.md
      - Command line: reference/cli.md
      - Output files: reference/outputs.md
      - Exit codes: reference/exit-codes.md
  - Explanation:
      - The method: explanation/method.md
      - The estimator's guarantee: explanation/fte.md
      - The GP and its uncertainty: explanation/gp.md
      - What the compensation guarantees: explanation/compensation.md
      - Generalisation and the guard: generalization.md
      - Validation against independent references: explanation/validation.md
      - Performance and how it is measured: explanation/performance.md
      - Architecture: architecture.md
  - Changelog: changelog.md
