"""Deployment: `StreamingAgent` (one episode on a shared backend, `agent`), the HTTP robot server app (`app`,
run by `tools/serve.py`) and the reference robot client (`client`, run by `tools/robot_client.py`)."""
