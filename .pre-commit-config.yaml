# The same gates as `make check`, run from the project's own .venv (no hook repositories to fetch):
#   pip install pre-commit && pre-commit install
repos:
  - repo: local
    hooks:
      - id: ruff-check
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
        name: mypy (installed layout)
        entry: tools/typecheck.sh
        language: system
        pass_filenames: false
        types: [python]
