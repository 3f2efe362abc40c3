# `pre-commit install` once; then ruff (lint + format) and mypy run on every commit, with the
# settings of pyproject.toml, as CI runs them (scripts/test.sh).
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: ruff format
        language: system
        types: [python]
      - id: mypy
        name: mypy direg_core
        entry: mypy
        language: system
        pass_filenames: false
        files: ^direg_core/
