"""Running the plant's servers: PostgreSQL, the MLflow server and the Prefect server under one
supervisor (:mod:`.services`, ``objreg services``)."""
