#!/bin/sh
# Prints the path of a working Python X.Y (usage: find_python.sh 3.13) and exits 0, or exits 1 printing nothing.
# Tried in order: pythonX.Y on PATH (a pyenv shim for a version that is not active fails and is passed over),
# pyenv's installed versions, the usual prefixes. make test uses it when PYTHON313 is not given.
want="$1"
for c in "python$want" \
         "${PYENV_ROOT:-$HOME/.pyenv}"/versions/"$want"*/bin/python"$want" \
         /usr/local/bin/python"$want" /usr/bin/python"$want" /opt/python"$want"/bin/python"$want"; do
    if "$c" -c "import sys; sys.exit('%d.%d' % sys.version_info[:2] != '$want')" >/dev/null 2>&1; then
        "$c" -c "import sys; print(sys.executable)"
        exit 0
    fi
done
exit 1
