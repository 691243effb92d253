site_name: fleetmap
site_description: Multi-robot collaborative mapping and exploration over Zenoh
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
hooks:
  - docs/hooks.py
nav:
  - Home: index.md
  - Concepts: concepts.md
  - Architecture: architecture.md
  - Guide:
      - Running: running.md
      - Strategies: strategies.md
      - Cells, encodings and links: cells-encodings-links.md
      - Sweeps and clusters: sweeps.md
      - Faults: faults.md
      - Recording and export: recording-export.md
      - ROS 2 topics: ros2.md
      - Several machines: deployment.md
      - Data: data.md
  - Reproducibility: reproducibility.md
  - Performance: performance.md
  - Results: results.md
  - Contributing: contributing.md
  - Reference:
      - Configuration: reference/config.md
      - metrics.json: reference/metrics.md
  - Changelog: changelog.md
