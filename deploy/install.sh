#!/usr/bin/env bash
# Install pheronet on a vehicle or a buoy: the project in a virtualenv under /opt/pheronet,
# the systemd units, the example configs under /etc/pheronet/examples, a `pheronet` system
# user, then `systemctl daemon-reload`. Idempotent: run it again to upgrade. See docs/DEPLOY.md.
#
#   sudo deploy/install.sh                        # from a checkout, online
#   sudo deploy/install.sh --wheelhouse /media/usb/wheels        # offline: pip --no-index
#   sudo deploy/install.sh --credentials fleet-creds/r1          # also install r1's credentials
#   DESTDIR=/tmp/stage deploy/install.sh --venv ~/.venv --no-pip  # stage a tree, no root effects
#
# Options:
#   --prefix DIR        install root of the project (default /opt/pheronet)
#   --sysconfdir DIR    configuration directory (default /etc/pheronet)
#   --unitdir DIR       systemd unit directory (default /etc/systemd/system)
#   --destdir DIR       stage everything under DIR (same as DESTDIR=DIR): no user is created,
#                       no ownership changed, systemctl is not called
#   --python PY         interpreter for the virtualenv (default python3; 3.11 or newer)
#   --venv DIR          use this existing virtualenv (PREFIX/venv becomes a link to it)
#   --wheelhouse DIR    install from wheels in DIR only (pip --no-index --find-links DIR)
#   --no-pip            do not pip-install the project (the virtualenv already has it)
#   --credentials DIR   install the files swarm-fleet init wrote for one process (DIR/<id>):
#                       zenoh-<id>.json5 (and .users) into SYSCONFDIR, 0640 root:pheronet
#   --no-system         never create the user nor call systemctl, even as root without DESTDIR
set -euo pipefail

say() { printf 'install.sh: %s\n' "$*"; }
die() { printf 'install.sh: %s\n' "$*" >&2; exit 2; }

SRC=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PREFIX=/opt/pheronet
SYSCONFDIR=/etc/pheronet
UNITDIR=/etc/systemd/system
DESTDIR=${DESTDIR:-}
PYTHON=python3
VENV=""
WHEELHOUSE=""
PIP=1
SYSTEM=1
CREDENTIALS=()

while [ $# -gt 0 ]; do
    case "$1" in
        --prefix) PREFIX=${2:?--prefix needs a directory}; shift 2 ;;
        --sysconfdir) SYSCONFDIR=${2:?--sysconfdir needs a directory}; shift 2 ;;
        --unitdir) UNITDIR=${2:?--unitdir needs a directory}; shift 2 ;;
        --destdir) DESTDIR=${2:?--destdir needs a directory}; shift 2 ;;
        --python) PYTHON=${2:?--python needs an interpreter}; shift 2 ;;
        --venv) VENV=${2:?--venv needs a directory}; shift 2 ;;
        --wheelhouse) WHEELHOUSE=${2:?--wheelhouse needs a directory}; shift 2 ;;
        --no-pip) PIP=0; shift ;;
        --no-system) SYSTEM=0; shift ;;
        --credentials) CREDENTIALS+=("${2:?--credentials needs a directory}"); shift 2 ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
        *) die "unknown option $1 (see --help)" ;;
    esac
done
for d in "$PREFIX" "$SYSCONFDIR" "$UNITDIR"; do
    case "$d" in /*) ;; *) die "$d: give absolute paths (they are written into the units)" ;; esac
done
[ -z "$DESTDIR" ] || DESTDIR=$(mkdir -p "$DESTDIR" && cd "$DESTDIR" && pwd)
[ -n "$DESTDIR" ] && SYSTEM=0
if [ "$SYSTEM" = 1 ] && [ "$(id -u)" != 0 ]; then
    die "run as root (or stage with --destdir DIR / DESTDIR=DIR, or pass --no-system)"
fi

# 1. The system user the services run as (its home is the state directory's parent).
if [ "$SYSTEM" = 1 ]; then
    if ! getent group pheronet >/dev/null; then
        groupadd --system pheronet
        say "created group pheronet"
    fi
    if ! getent passwd pheronet >/dev/null; then
        useradd --system --gid pheronet --home-dir /var/lib/pheronet --no-create-home \
            --shell /usr/sbin/nologin --comment "pheronet services" pheronet
        say "created user pheronet"
    fi
fi

# 2. The project in a virtualenv.
root=$DESTDIR$PREFIX
mkdir -p "$root"
if [ -n "$VENV" ]; then
    [ -x "$VENV/bin/python" ] || die "$VENV: not a virtualenv (no bin/python)"
    VENV=$(cd "$VENV" && pwd)
    if [ -e "$root/venv" ] && [ ! -L "$root/venv" ]; then
        die "$root/venv exists and is not a link: remove it to use --venv"
    fi
    ln -sfn "$VENV" "$root/venv"
    say "using the virtualenv $VENV"
elif [ ! -x "$root/venv/bin/python" ]; then
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
        || die "$PYTHON is older than 3.11 (pass --python)"
    "$PYTHON" -m venv "$root/venv"
    say "created the virtualenv $root/venv"
fi
if [ "$PIP" = 1 ]; then
    pip_args=(--disable-pip-version-check --quiet)
    [ -n "$WHEELHOUSE" ] && pip_args+=(--no-index --find-links "$WHEELHOUSE")
    "$root/venv/bin/python" -m pip install "${pip_args[@]}" --upgrade "$SRC[field]"
    say "installed pheronet[field] from $SRC into $root/venv"
fi
for exe in robot-agent node-server swarm-fleet; do
    [ -x "$root/venv/bin/$exe" ] || say "warning: $root/venv/bin/$exe is missing (pip install the project)"
done

# 3. The units, with the paths of this install.
mkdir -p "$DESTDIR$UNITDIR"
for unit in "$SRC"/deploy/systemd/*.service; do
    sed -e "s#/opt/pheronet#$PREFIX#g" -e "s#/etc/pheronet#$SYSCONFDIR#g" "$unit" \
        > "$DESTDIR$UNITDIR/$(basename "$unit").tmp"
    chmod 0644 "$DESTDIR$UNITDIR/$(basename "$unit").tmp"
    mv -f "$DESTDIR$UNITDIR/$(basename "$unit").tmp" "$DESTDIR$UNITDIR/$(basename "$unit")"
done
say "installed the units in $DESTDIR$UNITDIR"

# 4. Example configs (never over a real config) and the documentation.
mkdir -p "$DESTDIR$SYSCONFDIR/examples" "$root/share/doc"
install -m 0644 "$SRC"/deploy/examples/*.toml "$DESTDIR$SYSCONFDIR/examples/"
for mission in "$SRC"/deploy/missions/*.toml; do
    [ -e "$mission" ] && install -m 0644 "$mission" "$DESTDIR$SYSCONFDIR/examples/mission-$(basename "$mission")"
done
[ -f "$SRC/docs/DEPLOY.md" ] && install -m 0644 "$SRC/docs/DEPLOY.md" "$root/share/doc/DEPLOY.md"
say "examples in $DESTDIR$SYSCONFDIR/examples (copy and edit: robot-<id>.toml or node-<id>.toml, mission.toml)"

# 5. Credentials of this machine's process, readable by the service only.
for dir in "${CREDENTIALS[@]+"${CREDENTIALS[@]}"}"; do
    [ -d "$dir" ] || die "$dir: no such directory (give the DIR/<id> that swarm-fleet init wrote)"
    found=0
    for f in "$dir"/zenoh-*.json5 "$dir"/zenoh-*.users; do
        [ -e "$f" ] || continue
        install -m 0640 "$f" "$DESTDIR$SYSCONFDIR/$(basename "$f")"
        [ "$SYSTEM" = 1 ] && chown root:pheronet "$DESTDIR$SYSCONFDIR/$(basename "$f")"
        found=1
    done
    [ "$found" = 1 ] || die "$dir holds no zenoh-<id>.json5 (run swarm-fleet init first)"
    say "installed the credentials of $(basename "$dir") in $DESTDIR$SYSCONFDIR"
done

# 6. Tell systemd.
if [ "$SYSTEM" = 1 ] && command -v systemctl >/dev/null && [ -d /run/systemd/system ]; then
    systemctl daemon-reload
    say "systemctl daemon-reload done; next: systemctl enable --now robot-agent@<id> or node-server@<id>"
else
    say "staged only: no systemctl daemon-reload"
fi
