# The documentation site: pip install -e ".[docs]", then mkdocs serve (or mkdocs build --strict,
# which tests/test_docs.py runs). The pages are docs/*.md; the API reference is generated from
# the docstrings by mkdocstrings.
site_name: risk_control
site_description: Risk-averse feedback controllers for SDEs, by gradient descent–ascent
docs_dir: docs
theme:
  name: readthedocs
  navigation_depth: 3
validation:            # a broken link or anchor fails mkdocs build --strict
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
not_in_nav: |
  /tables/*.md
  /tables/held_out/*.md
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: null     # the docstrings are prose, not Google or NumPy sections
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            heading_level: 3
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
nav:
  - Home: index.md
  - Getting started:
      - The command line: cli.md
      - Using it from Python: python.md
      - Your own system or feedback: extending.md
  - Training that converges: training.md
  - The method: method.md
  - The study:
      - Overview and results: study.md
      - The study's report: results.md
      - Held-out seeds' report: held_out.md
      - Feedback comparison: feedback_comparison.md
  - Reference:
      - What is guaranteed: guarantees.md
      - The outputs tree: outputs.md
      - Checkpoints and exported files: checkpoints.md
      - Performance: performance.md
      - Scaling out: distributed.md
      - Architecture: architecture.md
      - API reference: api.md
