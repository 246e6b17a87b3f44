"""The process around the flows: the ``objreg`` command line (:mod:`.cli`), the process set-up
and the cold run of a learn request (:mod:`.runtime`), the warm worker and its socket
(:mod:`.worker`, :mod:`.worker_client`), the Prefect deployments (:mod:`.deployments`), and
the commands that use or move a model without a flow (:mod:`.inference`, :mod:`.registry`,
:mod:`.simulate`)."""
