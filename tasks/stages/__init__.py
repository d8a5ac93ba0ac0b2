"""The pipeline stages, one module each: its `StageSpec` (name and version: the key), its
parameters, its compute (read the stored inputs -> call `ivmp_core` -> write tables) and its `run`.

A stage module imports no other stage module (what it reads of another stage's output comes from
`tasks.storage.stage_outputs`) and no Prefect (`tasks.prefect_tasks` wraps every stage once);
`tests/test_layers.py` enforces both.
"""
