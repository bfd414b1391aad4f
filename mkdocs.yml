# The docs site: `make docs` serves it locally; `make test` builds it with --strict (a broken link or
# anchor fails). Pages are Markdown under docs/; README.md at the root is the short entry point.
site_name: mgpp — ManiGaussian++ you can run
site_description: A re-implementation of ManiGaussian++ (bimanual manipulation with a hierarchical Gaussian world model) on MuJoCo/robosuite
docs_dir: docs
site_dir: site
use_directory_urls: false  # plain .html files: the built site also reads from file:// without a server

theme:
  name: material
  font: false  # no Google Fonts request: the built site makes no external requests
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
    - toc.follow

nav:
  - Home: index.md
  - Get started:
      - The demo (make demo): demo.md
      - Glossary: glossary.md
  - The system:
      - Benchmark and tasks: benchmark.md
      - Data and demonstrations: data.md
      - LeRobot export and import: lerobot.md
      - Rendering: rendering.md
      - The agent and its options: agent.md
      - Training: training.md
      - Evaluation and diagnostics: evaluation.md
      - The 3D viewer (mgpp view): viewer.md
      - Beyond one machine (Ray, torchrun): cluster.md
  - Results:
      - Releases and results: releases.md
      - Five-task table (generated): results.md
      - Known limits: limits.md
  - Engineering:
      - Performance: performance.md
      - Reliability: reliability.md
      - Development: development.md
  - Experiments:
      - Experiments log: experiments.md
      - Retired configs: configs/retired/README.md

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details

validation:
  omitted_files: warn  # every page is in the nav
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn  # a link to a heading that does not exist fails the strict build
