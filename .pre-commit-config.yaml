# Optional for contributors: `pip install pre-commit && pre-commit install` runs the same checks as
# `make test` before each commit (ruff lint and format, mypy), with the tools of the project's .venv.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format
        language: system
        types: [python]
      - id: mypy
        name: mypy (core and algorithm)
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false
        types: [python]
