#!/usr/bin/env bash
# Random passwords for the principals: docker/secrets/credentials.txt (router dictionary) and
# docker/secrets/<user>.password. Never commit docker/secrets/.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
"$PY" -c "from cell.service.zconf import write_credentials; write_credentials('docker/secrets', ['cell', 'pendant', 'mes', 'viewer'])"
echo "wrote docker/secrets/ (credentials.txt, cell/pendant/mes/viewer.password)"
