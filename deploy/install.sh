#!/usr/bin/env bash
# Install the hil daemon as systemd services: the `hil` system user, a venv, the units, the configs.
#
#   sudo deploy/install.sh                 # from a checkout: venv in /opt/hil/venv, units, /etc/hil
#   deploy/install.sh --dry-run            # print every action instead of doing it (no root needed)
#   deploy/install.sh --root /tmp/img      # everything under /tmp/img (no useradd, no systemctl)
#
# Safe to run again: the venv is upgraded in place, a unit is written (and systemd reloaded) only when it
# changed, and a config the admin edited is never overwritten (the shipped version goes next to it as
# FILE.dist). See systemd/README.md.
set -euo pipefail
set -o errtrace # the ERR trap below also fires inside functions

PROG=install.sh
SCRIPT_DIR=$(cd -- "$(dirname -- "${BASH_SOURCE[0]}")" && pwd)

DRY_RUN=0
PREFIX=/opt/hil
SOURCE=$(dirname -- "$SCRIPT_DIR")
ROOT=
MAKE_VENV=1
PYTHON=python3
HIL_USER=hil
SERIAL_GROUP=dialout
UNIT_DIR=/etc/systemd/system
CONF_DIR=/etc/hil
UNITS_CHANGED=0

usage() {
    cat <<EOF
Usage: $PROG [--dry-run] [--prefix DIR] [--source DIR] [--root DIR] [--no-venv] [--python PY]

  --dry-run      print every action instead of doing it (changes nothing; root not needed)
  --prefix DIR   where the venv goes, as DIR/venv (default /opt/hil); the units' ExecStart follows it
  --source DIR   the hil source tree to install (default: the repository this script is in, $SOURCE)
  --root DIR     install under DIR instead of / (a staging tree or a test): paths in the installed
                 files stay as on the target; skips useradd, chown and systemctl
  --no-venv      do not create or update the venv (units and configs only)
  --python PY    the interpreter that creates the venv (default python3; hil needs 3.11 or later)
  -h, --help     this text
EOF
}

die() {
    echo "$PROG: error: $*" >&2
    exit 1
}
note() { echo "$PROG: $*"; }
# Any command failing under `set -e` says which one it was.
trap 'echo "$PROG: error: \"$BASH_COMMAND\" failed (exit $?, line $LINENO)" >&2' ERR

# Print a command (shell-quoted), and run it unless --dry-run. A failure stops the script even where
# `set -e` does not apply (inside a function called from an `if`).
run() {
    if ((DRY_RUN)); then
        printf '[dry-run]'
        printf ' %q' "$@"
        printf '\n'
        return 0
    fi
    printf '+'
    printf ' %q' "$@"
    printf '\n'
    "$@" || die "'$*' failed (exit $?)"
}

while (($#)); do
    case $1 in
    --dry-run) DRY_RUN=1 ;;
    --prefix | --source | --root | --python)
        (($# >= 2)) || die "$1 needs a value (see --help)"
        case $1 in
        --prefix) PREFIX=$2 ;;
        --source) SOURCE=$2 ;;
        --root) ROOT=$2 ;;
        --python) PYTHON=$2 ;;
        esac
        shift
        ;;
    --prefix=*) PREFIX=${1#*=} ;;
    --source=*) SOURCE=${1#*=} ;;
    --root=*) ROOT=${1#*=} ;;
    --python=*) PYTHON=${1#*=} ;;
    --no-venv) MAKE_VENV=0 ;;
    -h | --help)
        usage
        exit 0
        ;;
    *) die "unknown argument '$1' (see --help)" ;;
    esac
    shift
done

# --- checks ---------------------------------------------------------------------------------------------
case $PREFIX in
/*) ;;
*) die "--prefix must be an absolute path, got '$PREFIX'" ;;
esac
# The prefix is substituted into the unit files (sed) and must be one word in ExecStart=.
[[ $PREFIX =~ ^/[A-Za-z0-9._/+-]*$ ]] || die "--prefix may only contain letters, digits and ._/+- ('$PREFIX')"
PREFIX=${PREFIX%/}
[[ -n $PREFIX ]] || die "--prefix cannot be /"
if [[ -n $ROOT ]]; then
    [[ -d $ROOT ]] || die "--root $ROOT is not a directory"
    ROOT=$(cd -- "$ROOT" && pwd)
    [[ $ROOT != / ]] || ROOT=
fi
[[ -d $SOURCE ]] || die "--source $SOURCE is not a directory"
SOURCE=$(cd -- "$SOURCE" && pwd)
[[ -f $SOURCE/pyproject.toml ]] || die "$SOURCE has no pyproject.toml: not a hil source tree (--source DIR)"
for unit in hil@.service hil-router.service; do
    [[ -f $SOURCE/systemd/$unit ]] || die "$SOURCE/systemd/$unit is missing"
done
[[ -f $SOURCE/deploy/zenoh-router.json5 ]] || die "$SOURCE/deploy/zenoh-router.json5 is missing"
if ((!DRY_RUN)) && [[ -z $ROOT ]] && ((EUID != 0)); then
    die "run as root (sudo $0 ...), or use --dry-run to see the plan, or --root DIR to stage elsewhere"
fi
command -v "$PYTHON" >/dev/null || die "$PYTHON not found (--python PY): it makes the venv and the tokens"
if ((MAKE_VENV)); then
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' ||
        die "$PYTHON is $("$PYTHON" -c 'import sys; print(sys.version.split()[0])'); hil needs Python 3.11 or later"
fi

# Installed files are world-readable (the daemon runs as $HIL_USER); the token gets 0600 explicitly.
umask 022
if ((DRY_RUN)); then
    note "dry run: printing the actions, changing nothing"
fi
[[ -z $ROOT ]] || note "installing under --root $ROOT (no useradd, no chown, no systemctl)"

# A directory (and its parents) on the target, created if missing.
ensure_dir() {
    local dir=$1 mode=$2
    if [[ -d $dir ]]; then
        return 0
    fi
    run install -d -m "$mode" "$dir"
}

# Install $1 as $2 (mode $3) if $2 is missing or different. Returns 0 if it was (or would be) written.
install_if_changed() {
    local src=$1 dest=$2 mode=$3
    if [[ -f $dest ]] && cmp -s -- "$src" "$dest"; then
        note "unchanged: $dest"
        return 1
    fi
    run install -m "$mode" "$src" "$dest"
    return 0
}

# --- 1. the system user ---------------------------------------------------------------------------------
if [[ -n $ROOT ]]; then
    note "skipped (--root): system user '$HIL_USER' in group $SERIAL_GROUP"
elif getent passwd "$HIL_USER" >/dev/null; then
    if [[ " $(id -nG "$HIL_USER") " == *" $SERIAL_GROUP "* ]]; then
        note "unchanged: user $HIL_USER (in $SERIAL_GROUP)"
    else
        run usermod --append --groups "$SERIAL_GROUP" "$HIL_USER"
    fi
else
    getent group "$SERIAL_GROUP" >/dev/null || run groupadd --system "$SERIAL_GROUP"
    NOLOGIN=$(command -v nologin || true)
    [[ -n $NOLOGIN ]] || NOLOGIN=/usr/sbin/nologin
    run useradd --system --user-group --groups "$SERIAL_GROUP" --no-create-home --home-dir /nonexistent \
        --shell "$NOLOGIN" --comment "hil rig daemon" "$HIL_USER"
fi

# --- 2. the venv ----------------------------------------------------------------------------------------
VENV=$ROOT$PREFIX/venv
if ((MAKE_VENV)); then
    [[ -z $ROOT ]] || note "note: a venv is not relocatable; $VENV works at that path only"
    ensure_dir "$ROOT$PREFIX" 0755
    if [[ -x $VENV/bin/python ]]; then
        note "unchanged: venv $VENV exists (upgrading hil in it)"
    else
        run "$PYTHON" -m venv "$VENV"
    fi
    run "$VENV/bin/python" -m pip install --quiet --upgrade pip
    # The daemon's dependencies only: no extras (pybullet, Gymnasium, the test tools); a rig needs none.
    run "$VENV/bin/python" -m pip install --quiet --upgrade "$SOURCE"
else
    note "skipped (--no-venv): venv $VENV"
fi
# The units' Documentation= points here.
ensure_dir "$ROOT$PREFIX/systemd" 0755
install_if_changed "$SOURCE/systemd/README.md" "$ROOT$PREFIX/systemd/README.md" 0644 || true

# --- 3. the units ---------------------------------------------------------------------------------------
WORK=$(mktemp -d "${TMPDIR:-/tmp}/hil-install.XXXXXX")
trap 'rm -rf -- "$WORK"' EXIT
ensure_dir "$ROOT$UNIT_DIR" 0755
for unit in hil@.service hil-router.service; do
    # The units name /opt/hil; another --prefix is substituted (checked above to be sed-safe).
    sed "s#/opt/hil/#$PREFIX/#g" "$SOURCE/systemd/$unit" >"$WORK/$unit"
    [[ $PREFIX == /opt/hil ]] || note "$unit: /opt/hil replaced by $PREFIX (ExecStart=$PREFIX/venv/bin/hil)"
    if install_if_changed "$WORK/$unit" "$ROOT$UNIT_DIR/$unit" 0644; then
        UNITS_CHANGED=1
    fi
done

# --- 4. the configs: never overwrite an edited one ------------------------------------------------------
ensure_dir "$ROOT$CONF_DIR" 0755
shopt -s nullglob
CONFIGS=("$SOURCE"/deploy/*.toml "$SOURCE"/deploy/*.dbc "$SOURCE/deploy/zenoh-router.json5")
RIGS=()
for src in "${CONFIGS[@]}"; do
    name=$(basename -- "$src")
    dest=$ROOT$CONF_DIR/$name
    [[ $name != *.toml ]] || RIGS+=("${name%.toml}")
    if [[ ! -e $dest ]]; then
        run install -m 0644 "$src" "$dest"
    elif cmp -s -- "$src" "$dest"; then
        note "unchanged: $dest"
    elif [[ -f $dest.dist ]] && cmp -s -- "$src" "$dest.dist"; then
        note "kept: $dest (edited; the shipped version is $dest.dist)"
    else
        run install -m 0644 "$src" "$dest.dist"
        note "kept: $dest differs from the shipped version: compare with $dest.dist and merge by hand"
    fi
done

# --- 5. one command token per rig (0600, owner hil); never replaced once it exists ----------------------
# Every rig config: the shipped ones and any the admin added to /etc/hil (so a rerun makes their tokens).
for conf in "$ROOT$CONF_DIR"/*.toml; do
    rig=$(basename -- "$conf" .toml)
    [[ " ${RIGS[*]} " == *" $rig "* ]] || RIGS+=("$rig")
done
for rig in "${RIGS[@]}"; do
    token=$ROOT$CONF_DIR/$rig.token
    if [[ -e $token ]]; then
        note "unchanged: $token (exists)"
        continue
    fi
    if ((DRY_RUN)); then
        echo "[dry-run] create $token: a random token (secrets.token_urlsafe(32)), mode 0600, owner $HIL_USER"
        continue
    fi
    echo "+ create $token (mode 0600)"
    tmp=$(mktemp "$ROOT$CONF_DIR/.$rig.token.XXXXXX") # mktemp: mode 0600 from the start
    "$PYTHON" -c 'import secrets; print(secrets.token_urlsafe(32))' >"$tmp"
    chmod 0600 "$tmp"
    if [[ -z $ROOT ]]; then
        chown "$HIL_USER:$HIL_USER" "$tmp"
    fi
    mv -- "$tmp" "$token"
done
[[ -z $ROOT ]] || ((${#RIGS[@]} == 0)) || note "skipped (--root): chown $HIL_USER of the token files"

# --- 6. systemd -----------------------------------------------------------------------------------------
if ((!UNITS_CHANGED)); then
    note "units unchanged: no daemon-reload needed"
elif [[ -n $ROOT ]]; then
    note "skipped (--root): systemctl daemon-reload"
elif ! command -v systemctl >/dev/null; then
    note "systemctl not found: reload systemd yourself before enabling the units"
elif [[ ! -d /run/systemd/system ]]; then
    note "systemd is not running here: skipped systemctl daemon-reload"
else
    run systemctl daemon-reload
fi

# --- next steps -----------------------------------------------------------------------------------------
DONE="done"
if ((DRY_RUN)); then
    DONE="done (dry run: nothing was changed)"
fi
cat <<EOF

$PROG: $DONE. Next:
  1. Edit $CONF_DIR/beam-can.toml for the rig. Its [checkpoint] directory must be writable in the unit's
     sandbox: under /var/lib/hil/beam-can/ (StateDirectory=hil/%i), e.g.
     "/var/lib/hil/beam-can/checkpoints"; the shipped "/var/lib/hil/checkpoints/{rig_id}" works too.
     To accept remote commands add
       [telemetry]
       token_file = "$CONF_DIR/beam-can.token"
  2. systemctl enable --now hil@beam-can          # runs: hil run $CONF_DIR/beam-can.toml
     systemctl status hil@beam-can; journalctl -u hil@beam-can -f
  3. Optional, one per site: systemctl enable --now hil-router   # Zenoh router on tcp/0.0.0.0:7447
EOF
