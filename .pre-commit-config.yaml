# pre-commit install   (then every commit runs these; `pre-commit run --all-files` runs them now)
# The hooks use the project's virtual environment (scripts/setup.sh), so the versions are the
# ones CI uses (.ci/run -> scripts/lint.sh).
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/python -m ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/python -m ruff format --force-exclude --check
        language: system
        types: [python]
      - id: mypy
        name: mypy (nerf/)
        entry: .venv/bin/python -m mypy
        language: system
        pass_filenames: false
        files: ^nerf/
      - id: function-length
        name: functions of at most 60 lines
        entry: .venv/bin/python scripts/check_function_length.py --allow scripts/function_length_allow.txt
        language: system
        types: [python]
        files: ^(nerfkit|datagen|nerf|eval|bench)/
