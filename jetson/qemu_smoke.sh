#!/usr/bin/env bash
# Smoke test of pishgu-edge on aarch64 (Jetson Nano / Xavier NX CPUs) under qemu-user emulation.
#
# What it does, as root on an x86-64 Debian host:
#   1. installs Debian's qemu-user-static, debootstrap and zstd when missing;
#   2. mounts binfmt_misc and registers qemu-aarch64 when they are not already there;
#   3. unpacks a cached arm64 Debian bookworm tree (python3.11 + two venvs with PyPI's aarch64
#      wheels), building it first with `debootstrap --foreign` + second stage under qemu when the
#      cache is absent (5 to 25 minutes, by load; the tarball lives OUTSIDE the repo, see CACHE below);
#   4. copies the project source in and `pip install --no-deps`es it into each venv, offline
#      (the routes run in parallel, one per core);
#   5. runs `pishgu-edge info`, jetson/smoke.py (Predictor(MODEL).predict) and, in route current,
#      a short `pishgu-edge bench --domain ngsim` (the image's default command) in each venv, with
#      the emulated CPU set to a Cortex-A57 (Jetson Nano's core, ARMv8.0) by default, and checks
#      shape, finiteness and agreement with the same prediction made here on x86;
#   6. leaves the host as found (trap): unmounts what it mounted, unregisters qemu-aarch64 and
#      unmounts binfmt_misc when it was the one that set them up, removes its work tree.
#
# Routes (venvs in the tree):
#   current  pyproject.toml's [project].dependencies (numpy, onnxruntime>=1.16, scipy>=1.7), newest aarch64
#            wheels: what Dockerfile.jetson installs.
#   jp5      the same pinned to numpy==1.24.4 + onnxruntime==1.19.2 + scipy==1.10.1: the newest releases with cp38
#            wheels, i.e. what JetPack 5 (Ubuntu 20.04, Python 3.8) can run, here on Debian's
#            Python 3.11: Debian has no arm64 Python 3.8 (bookworm ships 3.11 only, bullseye
#            3.9), and no registry reachable from here ships one, so the Python 3.8 *interpreter*
#            is not emulated; that part is covered by check_wheels.sh (cp38 wheels resolve) and
#            the project's vermin 3.8 check.
#
# Facts this script works around (Debian's qemu 7.2):
#   - onnxruntime >= 1.2x segfaults on import when /proc/cpuinfo is the host's x86 one: a fake
#     arm64 /proc/cpuinfo is bind-mounted into the tree;
#   - onnxruntime 1.19.2 aborts unless /sys is mounted: sysfs is mounted read-only;
#   - pip in the tree must trust the host pip's CA bundle: it is copied in with the host pip's
#     http(s) index settings (only while building the cache; runs are offline).
#
# Usage: jetson/qemu_smoke.sh            run the smoke test
#        jetson/qemu_smoke.sh --cleanup  only undo what a run killed by SIGKILL left behind
#
# Environment knobs:
#   PISHGU_SRC            project source to install (default: this repo)
#   PISHGU_ARM64_CACHE    cache folder (default /var/cache/pishgu-edge-arm64)
#   PISHGU_ARM64_REBUILD  1: rebuild the cached tree even when present
#   PISHGU_ARM64_MAX_AGE_DAYS  rebuild a cached tree older than this (default 30)
#   PISHGU_ARM64_ROUTES   routes to run (default "current jp5")
#   PISHGU_QEMU_CPU       emulated CPU (default cortex-a57; e.g. cortex-a76, max)
#   PISHGU_SMOKE_MODEL    bundled model to predict with (default eth-paper)
#   PISHGU_SMOKE_BENCH    options of a short `pishgu-edge bench --domain ngsim` in route current
#                         (default "--frames 3 --warmup 1 --no-progress"; empty: no bench)
#   PISHGU_ARM64_WORKAROUNDS  default "cpuinfo sys" (fake arm64 /proc/cpuinfo, mounted /sys);
#                         set it to less to re-check whether a newer qemu still needs them
#   PISHGU_HOST_PYTHON    x86 python for the reference (needs numpy + onnxruntime); default:
#                         a venv in the cache with the same numpy/onnxruntime as route current
#   PISHGU_DEBIAN_MIRROR  Debian mirror for debootstrap (default: the host's apt source)
#
# Prints PASS/FAIL/NOTE lines; exits 0 only when every route passed.
set -Eeuo pipefail

RECIPE=3  # bump to force a rebuild of every cached tree
SUITE=bookworm
INCLUDE=python3,python3-venv,ca-certificates
JP5_PINS="numpy==1.24.4 onnxruntime==1.19.2 scipy==1.10.1"

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(cd "$HERE/.." && pwd)
SRC=$(cd "${PISHGU_SRC:-$REPO}" && pwd)
CACHE=${PISHGU_ARM64_CACHE:-/var/cache/pishgu-edge-arm64}
ROUTES=${PISHGU_ARM64_ROUTES:-current jp5}
QEMU_CPU_RUN=${PISHGU_QEMU_CPU:-cortex-a57}
MODEL=${PISHGU_SMOKE_MODEL:-eth-paper}
BENCH=${PISHGU_SMOKE_BENCH---frames 3 --warmup 1 --no-progress}
WORKAROUNDS=${PISHGU_ARM64_WORKAROUNDS-cpuinfo sys}
BINFMT=/proc/sys/fs/binfmt_misc
T0=$SECONDS
unset QEMU_CPU  # set again, on purpose, for the smoke runs only

say() { printf '[qemu_smoke %4ds] %s\n' "$((SECONDS - T0))" "$*"; }
die() { echo "FAIL qemu_smoke: $*"; exit 1; }

[[ $(id -u) == 0 ]] || die "must run as root (binfmt_misc, mounts, chroot)"
[[ -f $SRC/pyproject.toml ]] || die "no pyproject.toml in $SRC"
NATIVE=0
case $(uname -m) in
  aarch64) NATIVE=1 ;;
  x86_64) ;;
  *) die "unsupported host architecture $(uname -m)" ;;
esac

# ---------------------------------------------------------------- host tools
need=()
command -v debootstrap >/dev/null || need+=(debootstrap)
command -v zstd >/dev/null || need+=(zstd)
[[ $NATIVE == 1 || -x /usr/bin/qemu-aarch64-static ]] || need+=(qemu-user-static)
if ((${#need[@]})); then
  say "apt-get install ${need[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get install -y --no-install-recommends "${need[@]}" >/dev/null 2>&1 || {
    apt-get update >/dev/null 2>&1
    apt-get install -y --no-install-recommends "${need[@]}" >/dev/null
  } || die "apt-get install ${need[*]} failed"
fi

mkdir -p "$CACHE" /run/lock
# One run at a time on this host, whatever its cache: binfmt_misc is host-wide. What a run set up
# there is recorded in $OWNER (in /run: gone at reboot, like the binfmt entry itself).
LOCK=/run/lock/pishgu-edge-arm64.lock
OWNER=/run/pishgu-edge-arm64.binfmt-owner
exec 9>"$LOCK"
flock -w 1800 9 || die "another qemu_smoke run holds $LOCK"

# ---------------------------------------------------------------- cleanup (trap)
WORK=""
MOUNTS=()
BINFMT_MOUNTED=0
BINFMT_REGISTERED=0
BINFMT_ENABLED=0

mounts_under() {  # mount points at or below $1, deepest first
  awk -v p="$1" '$2 == p || index($2, p "/") == 1 { print $2 }' /proc/self/mounts | sort -r
}

umount_all_under() {
  local m
  for m in $(mounts_under "$1"); do umount "$m" 2>/dev/null || umount -l "$m" || true; done
}

remove_tree() {  # rm -rf only once nothing is mounted below it (a bound /dev must never go)
  local d=$1
  [[ -n $d && -d $d ]] || return 0
  umount_all_under "$d"
  if [[ -n $(mounts_under "$d") ]]; then
    echo "NOTE qemu_smoke: left $d in place: still mounted: $(mounts_under "$d" | tr '\n' ' ')"
    return 0
  fi
  rm -rf --one-file-system "$d"
}

unmount_tree() {
  local i
  for ((i = ${#MOUNTS[@]} - 1; i >= 0; i--)); do
    umount "${MOUNTS[i]}" 2>/dev/null || umount -l "${MOUNTS[i]}" || true
  done
  MOUNTS=()
}

cleanup() {
  local rc=$?
  trap '' INT TERM
  set +e
  unmount_tree
  [[ -n $WORK ]] && remove_tree "$WORK"
  if [[ $BINFMT_ENABLED == 1 ]]; then echo 0 >"$BINFMT/qemu-aarch64"; fi
  if [[ $BINFMT_REGISTERED == 1 && -e $BINFMT/qemu-aarch64 ]]; then echo -1 >"$BINFMT/qemu-aarch64"; fi
  if [[ $BINFMT_MOUNTED == 1 ]]; then umount "$BINFMT"; fi
  rm -f "$OWNER"
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# A run killed hard (SIGKILL past a timeout) cannot clean up: its work tree, and a binfmt set-up
# it recorded in $OWNER, are cleaned here by the next run.
for d in /var/tmp/pishgu-arm64.*; do
  [[ -d $d ]] || continue
  pid=$(cat "$d/.owner" 2>/dev/null || echo 0)
  if ! kill -0 "$pid" 2>/dev/null; then say "removing stale work tree $d"; remove_tree "$d"; fi
done
if [[ -f $OWNER ]]; then
  read -r opid omounted oregistered <"$OWNER" || true
  if ! kill -0 "${opid:-0}" 2>/dev/null; then
    BINFMT_MOUNTED=${omounted:-0}
    BINFMT_REGISTERED=${oregistered:-0}
  fi
fi

if [[ ${1:-} == --cleanup ]]; then  # after a run was killed: the trap undoes what it recorded
  say "cleanup only: binfmt_misc mounted by a dead run: $BINFMT_MOUNTED, registered: $BINFMT_REGISTERED"
  exit 0
fi

# ---------------------------------------------------------------- binfmt_misc + qemu-aarch64
if [[ $NATIVE == 0 ]]; then
  if ! mountpoint -q "$BINFMT"; then
    mount -t binfmt_misc binfmt_misc "$BINFMT" || die "cannot mount binfmt_misc on $BINFMT"
    BINFMT_MOUNTED=1
  fi
  if [[ ! -e $BINFMT/qemu-aarch64 ]]; then
    conf=/usr/lib/binfmt.d/qemu-aarch64.conf  # Debian's qemu-user-static: magic, mask, F flag
    [[ -f $conf ]] || die "$conf missing (qemu-user-static)"
    grep -v '^#' "$conf" | head -n1 | tr -d '\n' >"$BINFMT/register" || die "registering qemu-aarch64 failed"
    BINFMT_REGISTERED=1
  elif [[ $(head -n1 "$BINFMT/qemu-aarch64") != enabled ]]; then
    echo 1 >"$BINFMT/qemu-aarch64"
    BINFMT_ENABLED=1
  fi
  echo "$$ $BINFMT_MOUNTED $BINFMT_REGISTERED" >"$OWNER"
  say "binfmt: qemu-aarch64 via $(sed -n 's/^interpreter //p' "$BINFMT/qemu-aarch64")" \
      "(mounted by us: $BINFMT_MOUNTED, registered by us: $BINFMT_REGISTERED)"
fi

# ---------------------------------------------------------------- helpers for the tree
# The tree's processes see only this environment (nothing of the host's leaks in).
in_tree() {
  local root=$1
  shift
  chroot "$root" /usr/bin/env -i PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    HOME=/root LANG=C.UTF-8 PYTHONDONTWRITEBYTECODE=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    ${QEMU_CPU:+QEMU_CPU=$QEMU_CPU} "$@"
}

fake_cpuinfo() {  # an arm64 /proc/cpuinfo for as many CPUs as the host has
  local part n i
  case $QEMU_CPU_RUN in
    cortex-a53) part=0xd03 ;; cortex-a72) part=0xd08 ;; cortex-a76) part=0xd0b ;;
    neoverse-n1) part=0xd0c ;; *) part=0xd07 ;;  # Cortex-A57 (Jetson Nano, Jetson TX2)
  esac
  n=$(getconf _NPROCESSORS_CONF)
  for ((i = 0; i < n; i++)); do
    printf 'processor\t: %d\nBogoMIPS\t: 38.40\n' "$i"
    printf 'Features\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 cpuid\n'
    printf 'CPU implementer\t: 0x41\nCPU architecture: 8\nCPU variant\t: 0x1\n'
    printf 'CPU part\t: %s\nCPU revision\t: 1\n\n' "$part"
  done
}

mount_tree() {  # proc with a fake arm64 cpuinfo, read-only sysfs, the host's /dev
  local root=$1
  mount -t proc proc "$root/proc" || die "mount proc in $root"
  MOUNTS+=("$root/proc")
  if [[ " $WORKAROUNDS " == *" cpuinfo "* ]]; then
    fake_cpuinfo >"$root/etc/pishgu-arm64-cpuinfo"
    mount --bind "$root/etc/pishgu-arm64-cpuinfo" "$root/proc/cpuinfo" || die "mount fake cpuinfo"
    MOUNTS+=("$root/proc/cpuinfo")
  fi
  if [[ " $WORKAROUNDS " == *" sys "* ]]; then
    mount -t sysfs -o ro,nosuid,nodev,noexec sysfs "$root/sys" || die "mount sysfs in $root"
    MOUNTS+=("$root/sys")
  fi
  mount --bind /dev "$root/dev" || die "bind-mount /dev in $root"
  MOUNTS+=("$root/dev")
}

host_mirror() {
  if [[ -n ${PISHGU_DEBIAN_MIRROR:-} ]]; then echo "$PISHGU_DEBIAN_MIRROR"; return; fi
  local m
  m=$(cat /etc/apt/sources.list.d/*.sources 2>/dev/null | sed -n 's/^URIs:[[:space:]]*//p' |
      tr ' ' '\n' | grep -E '^https?://.*/debian/?$' | head -n1 || true)
  [[ -n $m ]] || m=$(grep -hE '^deb[[:space:]]+https?://[^ ]+/debian/?[[:space:]]' \
                     /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null |
                     awk '{print $2}' | head -n1 || true)
  echo "${m:-http://deb.debian.org/debian}"
}

# From pyproject.toml: "build" = [build-system].requires (pip's default when absent),
# "deps" = [project].dependencies; one word per requirement, whitespace removed.
pyproject() {
  python3 - "$SRC/pyproject.toml" "$1" <<'EOF'
import sys
try:
    import tomllib
except ImportError:
    import tomli as tomllib
with open(sys.argv[1], "rb") as f:
    doc = tomllib.load(f)
if sys.argv[2] == "build":
    reqs = doc.get("build-system", {}).get("requires", ["setuptools>=40.8.0", "wheel"])
else:
    reqs = doc.get("project", {}).get("dependencies", [])
print(" ".join(sorted("".join(r.split()) for r in reqs)))
EOF
}

# The host pip's certificate bundle and http(s) indexes, as a pip.conf for the tree.
host_pip_conf() {
  local root=$1 cfg cert="" idx="" extra="" trusted="" k v
  cfg=$(python3 -m pip config list 2>/dev/null || true)
  while IFS= read -r line; do
    k=${line%%=*}; k=${k##*.}
    v=${line#*=}; v=${v#\'}; v=${v%\'}
    case $k in
      cert) [[ -z $cert && -f $v ]] && cert=$v ;;
      index-url) [[ -z $idx ]] && idx=$v ;;
      extra-index-url) extra="$extra $v" ;;
      trusted-host) trusted="$trusted $v" ;;
    esac
  done <<<"$cfg"
  for v in "${PIP_CERT:-}" "${REQUESTS_CA_BUNDLE:-}" "${SSL_CERT_FILE:-}" /etc/ssl/certs/ca-certificates.crt; do
    [[ -z $cert && -n $v && -f $v ]] && cert=$v
  done
  [[ -n ${PIP_INDEX_URL:-} ]] && idx=$PIP_INDEX_URL
  extra="$extra ${PIP_EXTRA_INDEX_URL:-}"
  keep_http() { tr ' ' '\n' | grep -E '^https?://' | sort -u | tr '\n' ' ' || true; }
  idx=$(echo "$idx" | keep_http)
  extra=$(echo "$extra" | keep_http)
  mkdir -p "$root/usr/local/share/pishgu"
  {
    echo "[global]"
    echo "timeout = 180"
    if [[ -n $cert ]]; then
      cp "$cert" "$root/usr/local/share/pishgu/host-ca.pem"
      echo "cert = /usr/local/share/pishgu/host-ca.pem"
    fi
    [[ -n ${idx// /} ]] && echo "index-url = ${idx%% *}"
    [[ -n ${extra// /} ]] && echo "extra-index-url = $extra"
    [[ -n ${trusted// /} ]] && echo "trusted-host = $trusted"
  } >"$root/etc/pip.conf"
  say "tree pip.conf: cert from ${cert:-<none>}, index ${idx:-<PyPI>}"
}

# ---------------------------------------------------------------- the cached tree
BREQ=$(pyproject build) || die "cannot read [build-system] of $SRC/pyproject.toml"
DEPS=$(pyproject deps) || die "cannot read [project].dependencies of $SRC/pyproject.toml"
[[ -n $DEPS ]] || DEPS="numpy onnxruntime>=1.16 scipy>=1.7"
# current: the project's runtime dependencies as declared, newest wheels (= the image);
# jp5: the same, pinned to the newest releases that have cp38 wheels (JetPack 5).
declare -A ROUTE_REQS=([current]="$DEPS" [jp5]="$DEPS $JP5_PINS")
for r in $ROUTES; do [[ -n ${ROUTE_REQS[$r]:-} ]] || die "unknown route '$r' (known: ${!ROUTE_REQS[*]})"; done
KEY=$( {
  echo "$RECIPE $SUITE $INCLUDE $BREQ"
  for r in $(printf '%s\n' "${!ROUTE_REQS[@]}" | sort); do echo "$r ${ROUTE_REQS[$r]}"; done
} | sha256sum | cut -c1-16)
TARBALL=$CACHE/$SUITE-arm64-$KEY.tar.zst

build_cache() {
  local tree=$1 mirror log=$CACHE/build.log r
  mirror=$(host_mirror)
  say "building the arm64 $SUITE tree from $mirror (log: $log; 5 to 25 minutes)"
  : >"$log"
  debootstrap --foreign --arch=arm64 --variant=minbase --include="$INCLUDE" \
    "$SUITE" "$tree" "$mirror" >>"$log" 2>&1 || { tail -n 20 "$log"; die "debootstrap (first stage) failed"; }
  say "debootstrap first stage done; second stage under qemu"
  in_tree "$tree" /debootstrap/debootstrap --second-stage >>"$log" 2>&1 ||
    { tail -n 20 "$log"; die "debootstrap --second-stage failed"; }
  cp /etc/resolv.conf "$tree/etc/resolv.conf"
  host_pip_conf "$tree"
  mount_tree "$tree"
  for r in $(printf '%s\n' "${!ROUTE_REQS[@]}" | sort); do
    say "venv $r: pip install ${ROUTE_REQS[$r]} (+ build backend: $BREQ)"
    # shellcheck disable=SC2086  # the requirement lists are word lists on purpose
    { in_tree "$tree" python3 -m venv "/opt/venv-$r" &&
      in_tree "$tree" "/opt/venv-$r/bin/pip" install --progress-bar off -U setuptools wheel &&
      in_tree "$tree" "/opt/venv-$r/bin/pip" install --progress-bar off ${ROUTE_REQS[$r]} $BREQ &&
      in_tree "$tree" sh -c "/opt/venv-$r/bin/pip freeze > /opt/venv-$r/pishgu-freeze.txt"; } >>"$log" 2>&1 ||
      { tail -n 30 "$log"; die "pip install in venv $r failed"; }
  done
  unmount_tree
  rm -rf "$tree/var/cache/apt/archives/"*.deb "$tree/var/lib/apt/lists/"* "$tree/root/.cache"
  say "packing the tree"
  tar -C "$tree" --one-file-system --numeric-owner -cf - . | zstd -q -f -T0 -3 -o "$TARBALL.part" ||
    die "packing the tree failed"
  mv "$TARBALL.part" "$TARBALL"
  find "$CACHE" -maxdepth 1 -name "$SUITE-arm64-*.tar.zst" ! -name "$(basename "$TARBALL")" -delete
  say "cached $(du -h "$TARBALL" | cut -f1) at $TARBALL"
}

WORK=$(mktemp -d /var/tmp/pishgu-arm64.XXXXXX)
# The tree lives in a tmpfs: unpacking is quicker and removing it is one umount (an rm -rf of
# its ~20k files takes a minute on a busy disk).
# remove_tree (in the trap) unmounts it.
mount -t tmpfs -o size=6g,mode=0755 pishgu-arm64 "$WORK" || say "no tmpfs: the tree goes to disk"
echo $$ >"$WORK/.owner"
TREE=$WORK/root
mkdir "$TREE"
MAX_AGE=${PISHGU_ARM64_MAX_AGE_DAYS:-30}  # so that route current stays current
if [[ -f $TARBALL && -n $(find "$TARBALL" -mtime +"$MAX_AGE") ]]; then
  say "cached tree older than $MAX_AGE days: rebuilding"
  PISHGU_ARM64_REBUILD=1
fi
if [[ ${PISHGU_ARM64_REBUILD:-0} == 1 || ! -f $TARBALL ]]; then
  build_cache "$TREE"
else
  say "unpacking cached tree $(basename "$TARBALL")"
  zstd -q -dc "$TARBALL" | tar -C "$TREE" --numeric-owner -xf - || die "unpacking $TARBALL failed"
fi
[[ -d $TREE/opt ]] || die "tree in $TREE is incomplete"

# ---------------------------------------------------------------- host reference (x86)
say "x86 reference prediction"
HOSTPY=${PISHGU_HOST_PYTHON:-}
if [[ -z $HOSTPY ]]; then
  np_v=$(sed -n 's/^numpy==//p' "$TREE/opt/venv-current/pishgu-freeze.txt")
  ort_v=$(sed -n 's/^onnxruntime==//p' "$TREE/opt/venv-current/pishgu-freeze.txt")
  hreqs="numpy==$np_v onnxruntime==$ort_v $DEPS"
  hv=$CACHE/host-venv-$(echo "$hreqs" | sha256sum | cut -c1-12)
  if [[ ! -f $hv/.complete ]]; then
    find "$CACHE" -maxdepth 1 -name 'host-venv-*' -type d -exec rm -rf {} +
    say "host venv: $hreqs (numpy and onnxruntime as in the tree's route current)"
    # shellcheck disable=SC2086
    { python3 -m venv "$hv" &&
      "$hv/bin/pip" install -q --progress-bar off $hreqs; } >"$CACHE/host-venv.log" 2>&1 ||
      { tail -n 20 "$CACHE/host-venv.log"; rm -rf "$hv"; die "host venv install failed"; }
    touch "$hv/.complete"
  fi
  HOSTPY=$hv/bin/python
fi
PKGROOT=$SRC
[[ -d $SRC/src/pishgu_edge ]] && PKGROOT=$SRC/src
mkdir -p "$TREE/smoke"
cp "$HERE/smoke.py" "$TREE/smoke/smoke.py"
"$HOSTPY" "$HERE/smoke.py" make-input "$TREE/smoke/input.npy"
host_log=$WORK/host.txt
if ! (cd "$WORK" && PYTHONPATH=$PKGROOT "$HOSTPY" "$HERE/smoke.py" predict --model "$MODEL" \
        "$TREE/smoke/input.npy" "$WORK/ref-x86.npz") >"$host_log" 2>&1; then
  sed 's/^/    /' "$host_log"
  die "the x86 reference prediction failed"
fi
sed 's/^/  x86: /' "$host_log"

# ---------------------------------------------------------------- the project, into each venv
say "copying $SRC into the tree (one copy per route: setuptools builds in the source folder)"
for r in $ROUTES; do
  mkdir -p "$TREE/src/$r/pishgu-edge"
  tar -C "$SRC" --exclude=./.git --exclude=.venv --exclude=__pycache__ --exclude='*.egg-info' \
      --exclude=./build --exclude=./dist --exclude=./.cache --exclude=./runs --exclude=.pytest_cache \
      --exclude=.ruff_cache --exclude=.hypothesis --exclude=.mypy_cache -cf - . |
    tar -C "$TREE/src/$r/pishgu-edge" -xf -
done
mount_tree "$TREE"
export QEMU_CPU=$QEMU_CPU_RUN
[[ $NATIVE == 1 ]] && unset QEMU_CPU
say "emulated CPU: ${QEMU_CPU:-native} ($(in_tree "$TREE" uname -m)); routes run in parallel"

# One route: install, info, predict + compare, (current) bench. Prints its report; 0 = passed.
run_route() {
  local r=$1 t_r=$SECONDS t=$SECONDS v=/opt/venv-$1 log=$WORK/$1.log src=/src/$1/pishgu-edge
  lap() { LAP="$((SECONDS - t)) s"; t=$SECONDS; }
  echo "---- route $r: $(grep -iE '^(numpy|onnxruntime|scipy)==' "$TREE$v/pishgu-freeze.txt" | tr '\n' ' ')"
  if ! in_tree "$TREE" "$v/bin/pip" install -q --no-deps --no-build-isolation --no-index "$src" >"$log" 2>&1; then
    sed 's/^/    /' "$log"
    echo "FAIL route $r: pip install --no-deps of the project"
    return 1
  fi
  rm -rf "$TREE$src/build"  # installed into the venv: nothing below imports from /src
  lap
  echo "PASS route $r: pip install --no-deps --no-build-isolation $src ($LAP)"
  if ! in_tree "$TREE" "$v/bin/pishgu-edge" info >"$log" 2>&1; then
    sed 's/^/    /' "$log"
    echo "FAIL route $r: pishgu-edge info"
    return 1
  fi
  if [[ $r == current ]]; then sed 's/^/    | /' "$log"; else head -n1 "$log" | sed 's/^/    | /'; fi
  lap
  echo "PASS route $r: pishgu-edge info ($LAP)"
  if ! in_tree "$TREE" "$v/bin/python" /smoke/smoke.py predict --model "$MODEL" \
        /smoke/input.npy "/smoke/out-$r.npz" >"$log" 2>&1; then
    sed 's/^/    /' "$log"
    echo "FAIL route $r: predict"
    return 1
  fi
  sed 's/^/  /' "$log"
  lap
  echo "  (predict: $LAP)"
  if ! "$HOSTPY" "$HERE/smoke.py" compare "$WORK/ref-x86.npz" "$TREE/smoke/out-$r.npz" | sed 's/^/  /'; then
    echo "FAIL route $r: arm64 and x86 predictions disagree"
    return 1
  fi
  if [[ $r == current && -n $BENCH ]]; then
    # The image's default command (bench --domain ngsim), cut to a few frames: emulated timings
    # mean nothing, but it must run.
    # shellcheck disable=SC2086
    if ! in_tree "$TREE" "$v/bin/pishgu-edge" bench --domain ngsim $BENCH >"$log" 2>&1; then
      sed 's/^/    /' "$log"
      echo "FAIL route $r: pishgu-edge bench --domain ngsim $BENCH"
      return 1
    fi
    echo "    (emulated CPU: the bench's timings below say nothing about a Jetson)"
    sed 's/^/    | /' "$log"
    lap
    echo "PASS route $r: pishgu-edge bench --domain ngsim $BENCH ($LAP)"
  fi
  echo "PASS route $r ($((SECONDS - t_r)) s)"
}

declare -A PIDS=()
for r in $ROUTES; do
  run_route "$r" >"$WORK/$r.out" 2>&1 &
  PIDS[$r]=$!
done
FAILED=()
for r in $ROUTES; do
  wait "${PIDS[$r]}" || FAILED+=("$r")
  cat "$WORK/$r.out"
done

echo "NOTE Python 3.8 interpreter not emulated: no arm64 Python 3.8 from Debian or the" \
     "registries; the jp5 route runs its numpy/onnxruntime pins on Python 3.11, and" \
     "check_wheels.sh checks the cp38 wheels resolve"
if ((${#FAILED[@]})); then
  echo "FAIL qemu_smoke: route(s) ${FAILED[*]} failed ($((SECONDS - T0)) s)"
  exit 1
fi
echo "PASS qemu_smoke: routes $ROUTES on aarch64 ($QEMU_CPU_RUN) agree with x86 ($((SECONDS - T0)) s)"
