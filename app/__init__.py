"""The operator app: a viser server that wires a trial to the browser (issue: the operator app)."""
