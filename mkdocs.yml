# The documentation site: `pip install -e ".[docs]"`, then `mkdocs serve` (live) or
# `mkdocs build --strict` (what .ci/run does; the site goes to site/, git-ignored).
site_name: energyjax
site_description: Energy-space modelling and control of power-system components, differentiable in JAX
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: light mode}

# Generated tables, included into their pages with `--8<--` rather than pages themselves.
exclude_docs: |
  results/*/*.md
  javascripts/mathjax/README.md

# Broken links and anchors fail the strict build.
validation:
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
      toc_depth: 3
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  # The docstrings' and pages' $...$ and $$...$$, rendered by MathJax (below). Not the
  # "smart" dollar, which takes no `$` next to a space for maths (`check_plant`'s `$P + $`).
  - pymdownx.arithmatex:
      generic: true
      smart_dollar: false
  - pymdownx.snippets:
      base_path: [docs]
      check_paths: true

extra_css:
  - stylesheets/extra.css

extra_javascript:
  - javascripts/mathjax.js
  # shipped with the site (no CDN): the maths renders where the browser has no network
  - javascripts/mathjax/tex-svg.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          # The repository root: `energyjax` from energyjax/, and the tuning package
          # from tuning/ (installed as energyjax.tuning through a setuptools
          # package-dir mapping, which griffe's static analysis does not follow).
          paths: [.]
          options:
            docstring_style: null      # the docstrings are markdown ("**Arguments:**")
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_bases: true
            show_signature_annotations: true
            separate_signature: true
            line_length: 88            # signatures formatted by ruff (the docs extra)
            signature_crossrefs: false
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            heading_level: 3

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - How-to guides:
      - Write a component: guides/write-a-component.md
      - Tune gains: guides/tune-gains.md
      - Digital control: guides/digital.md
      - Start from rest and regenerating loads: guides/start-up.md
      - Build a DC network: guides/networks.md
      - Run a Monte Carlo: guides/monte-carlo.md
      - Run on GPUs and several hosts: guides/gpus-and-hosts.md
      - Bad input and failures: guides/failures.md
      - The command line: guides/cli.md
  - How it works:
      - Architecture: explanation/architecture.md
      - Solvers and exact-sign SMC: explanation/solvers.md
  - Results:
      - The paper, reproduced: results/paper.md
      - Gain tuning: results/tuning.md
      - Monte Carlo: results/montecarlo.md
      - Notebooks: notebooks.md
      - Benchmarks: benchmarks.md
  - API reference:
      - Overview: api/index.md
      - Plants: api/plants.md
      - Loads: api/loads.md
      - Energy space: api/energy.md
      - Controllers: api/controllers.md
      - Simulation and solvers: api/simulate.md
      - Results and metrics: api/solution.md
      - Checking a component: api/check.md
      - Batches and Monte Carlo: api/batch.md
      - Networks: api/network.md
      - Gain tuning (energyjax.tuning): api/tuning.md
      - Files and resume (energyjax.io): api/io.md
  - What is not done: limitations.md
  - Tests: tests.md
