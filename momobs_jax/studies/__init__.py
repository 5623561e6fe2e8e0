"""Studies: ``config`` (TOML -> a frozen, typed StudyConfig), ``metrics`` (each named by a
MetricKey), ``runner`` (chunked, resumable, sharded; ``simulate_run`` re-simulates one run),
``storage`` (the folder: manifest, chunk files, claims), ``results`` (the labelled array, read
back and summarised); the step-response study; bundled study configs and tuned gains.
"""
