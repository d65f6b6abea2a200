#!/usr/bin/env bash
# The virtual environment of `make demo` and `make test`: .venv with the project (editable) and
# its test extras, installed by uv (one resolve, parallel unpacking; the same versions pip picks;
# figures: benchmarks/install_speed.sh), with pip's own configuration passed on (its find-links,
# index URLs and constraint files, from config files and PIP_* variables, as `pip config list`
# shows them), so uv takes the same wheels pip would. Like pip, it compiles the bytecode at
# install: where PYTHONDONTWRITEBYTECODE is set (this machine) nothing would write it later, and
# every process would compile torch again on import. When uv cannot be installed or fails, pip
# does the install.
#
#   bash scripts/install.sh [PYTHON]     PYTHON: the interpreter to make the venv with (python3)
#   JUMPSTART_INSTALLER=pip               install with pip only (default: uv)
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${1:-python3}"
VENV=.venv
BIN="$VENV/bin"
test -x "$BIN/python" || "$PY" -m venv "$VENV"

pip_install() {
  "$BIN/python" -m pip install --quiet --upgrade pip
  PYTHONWARNINGS="ignore:Editable installation" "$BIN/python" -m pip install --quiet -e ".[test]"
}

uv_args=()
cert=""
while IFS= read -r line; do
  key="${line%%=*}"
  value="${line#*=}"
  value="${value#\'}"
  value="${value%\'}"
  case "${key##*.}" in
    find-links) for v in $value; do uv_args+=(--find-links "$v"); done ;;
    index-url) uv_args+=(--index-url "$value") ;;
    extra-index-url) for v in $value; do uv_args+=(--extra-index-url "$v"); done ;;
    constraint) for v in $value; do uv_args+=(--constraint "$v"); done ;;
    cert) cert="$value" ;;
  esac
done < <("$BIN/python" -m pip config list 2>/dev/null || true)

uv_env=(PYTHONWARNINGS="ignore:Editable installation")
if [ -n "$cert" ]; then uv_env+=(SSL_CERT_FILE="$cert"); fi  # pip's CA bundle, when it names one

if [ "${JUMPSTART_INSTALLER:-uv}" = pip ]; then
  pip_install
elif "$BIN/python" -m pip install --quiet uv 2>/dev/null; then
  # pip reads every index it is given and takes the best match: so does uv with this strategy
  if ! env "${uv_env[@]}" "$BIN/uv" pip install --quiet --python "$BIN/python" --index-strategy unsafe-best-match \
      --compile-bytecode \
      "${uv_args[@]}" -e ".[test]"; then
    echo "install: uv failed; installing with pip" >&2
    pip_install
  fi
else
  echo "install: uv could not be installed; installing with pip" >&2
  pip_install
fi
"$BIN/python" -m pip check
