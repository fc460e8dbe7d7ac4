#!/usr/bin/env bash
# Do the runtime's dependencies resolve as aarch64 *wheels* (no source builds on a Jetson) for
# each Python/glibc we ship to?  Uses the host's pip (and its configuration: certificates,
# indexes) with `pip download --only-binary=:all: --platform ... --python-version ...` into a
# temp dir, so it runs on any host architecture and installs nothing.
#
# Targets:
#   image  Dockerfile.jetson: python:3.11-slim-bookworm, CPython 3.11, glibc 2.36
#   jp5    JetPack 5.x (L4T r35, Ubuntu 20.04): CPython 3.8, glibc 2.31. onnxruntime 1.19.2 is
#          the newest release with cp38 wheels, numpy 1.24.4 the newest numpy and scipy 1.10.1 the
#          newest scipy for 3.8: the
#          project's own requirements must resolve to wheels there, and those pins must too.
#   jp6    JetPack 6.x (L4T r36, Ubuntu 22.04): CPython 3.10, glibc 2.35
# (JetPack 4 / Ubuntu 18.04 ships Python 3.6, which onnxruntime>=1.16 does not support: on a
# Nano with JetPack 4 use the container.)
#
# Requirements come from pyproject.toml's [project].dependencies (default: numpy,
# onnxruntime>=1.16, scipy>=1.7). Prints the wheel file names that resolved, then PASS/FAIL lines; exits
# non-zero on any failure.
set -Eeuo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
SRC=$(cd "${PISHGU_SRC:-$HERE/..}" && pwd)
PY=${PISHGU_PIP_PYTHON:-python3}
T0=$SECONDS
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT

REQS=()
if [[ -f $SRC/pyproject.toml ]]; then
  mapfile -t REQS < <("$PY" - "$SRC/pyproject.toml" <<'EOF' 2>/dev/null || true
import sys
try:
    import tomllib
except ImportError:
    import tomli as tomllib
with open(sys.argv[1], "rb") as f:
    for r in tomllib.load(f).get("project", {}).get("dependencies", []):
        print(r)
EOF
  )
fi
((${#REQS[@]})) || REQS=(numpy "onnxruntime>=1.16" "scipy>=1.7")

platforms() {  # manylinux tags a glibc 2.$1 aarch64 system accepts, newest first
  local max=$1 m
  echo --platform
  echo manylinux2014_aarch64
  for ((m = max; m >= 17; m--)); do echo --platform; echo "manylinux_2_${m}_aarch64"; done
}

# check NAME PYVER GLIBC_MINOR REQUIREMENT...
check() {
  local name=$1 pyver=$2 glibc=$3
  shift 3
  local dir=$TMP/$name log=$TMP/$name.log abi
  abi=cp${pyver//./}
  mkdir -p "$dir"
  local plat
  mapfile -t plat < <(platforms "$glibc")
  if ! "$PY" -m pip download --quiet --progress-bar off --disable-pip-version-check \
      --only-binary=:all: --implementation cp --python-version "$pyver" --abi "$abi" --abi abi3 --abi none \
      "${plat[@]}" --dest "$dir" "$@" >"$log" 2>&1; then
    grep -v "^WARNING: Location 'file:" "$log" | tail -n 15 | sed 's/^/    /'
    echo "FAIL wheels $name (cp$pyver aarch64, glibc 2.$glibc): $* did not resolve to wheels"
    return 1
  fi
  local f bad=0
  echo "  $name (CPython $pyver, aarch64, glibc 2.$glibc): $*"
  for f in "$dir"/*; do
    f=$(basename "$f")
    echo "    $f"
    case $f in
      *.whl) ;;
      *) bad=1; echo "    ^ not a wheel" ;;
    esac
    case $f in
      *-none-any.whl|*aarch64*.whl) ;;
      *) bad=1; echo "    ^ not an aarch64 or pure-Python wheel" ;;
    esac
  done
  for f in numpy onnxruntime scipy; do  # scipy: the neighbour search's k-d tree
    if ! compgen -G "$dir/$f-*aarch64*.whl" >/dev/null; then
      bad=1; echo "    no aarch64 wheel of $f"
    fi
  done
  if ((bad)); then
    echo "FAIL wheels $name"
    return 1
  else
    echo "PASS wheels $name: numpy $(version_of "$name" numpy), onnxruntime $(version_of "$name" onnxruntime)," \
      "scipy $(version_of "$name" scipy)"
  fi
}

# A version, from the file names in a target's folder.
version_of() { compgen -G "$TMP/$1/$2-*.whl" | head -n1 | xargs -r basename | cut -d- -f2; }

echo "requirements (pyproject.toml): ${REQS[*]}"
# The targets download in parallel (each pip download is mostly network wait).
TARGETS=(
  "image 3.11 36"
  "jp5 3.8 31"
  "jp5-pins 3.8 31 numpy==1.24.4 onnxruntime==1.19.2 scipy==1.10.1"
  "jp6 3.10 35"
)
PIDS=()
for t in "${TARGETS[@]}"; do
  read -r -a a <<<"$t"
  check "${a[0]}" "${a[1]}" "${a[2]}" "${REQS[@]}" "${a[@]:3}" >"$TMP/${a[0]}.out" 2>&1 &
  PIDS+=($!)
done
FAILS=0
for i in "${!TARGETS[@]}"; do
  wait "${PIDS[i]}" || FAILS=$((FAILS + 1))
  cat "$TMP/$(cut -d' ' -f1 <<<"${TARGETS[i]}").out"
done

if [[ -d $TMP/jp5 ]]; then
  ort=$(version_of jp5 onnxruntime)
  np=$(version_of jp5 numpy)
  sp=$(version_of jp5 scipy)
  if [[ $ort == 1.19.2 && $np == 1.24.4 && $sp == 1.10.1 ]]; then
    echo "PASS jp5 newest cp38: onnxruntime $ort, numpy $np, scipy $sp (as expected for JetPack 5)"
  else
    echo "NOTE jp5 newest cp38: onnxruntime ${ort:-?}, numpy ${np:-?}, scipy ${sp:-?} (expected 1.19.2 / 1.24.4 / 1.10.1)"
  fi
fi

if ((FAILS)); then
  echo "FAIL check_wheels: $FAILS target(s) failed ($((SECONDS - T0)) s)"
  exit 1
fi
echo "PASS check_wheels: all targets resolve to aarch64 wheels ($((SECONDS - T0)) s)"
