# Shared by the scripts: install what the project needs when it is missing.

say() { printf '==> %s\n' "$*" >&2; }

have_pg_binaries() {
    command -v initdb >/dev/null 2>&1 || ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1
}

# Installs Debian package $1 with apt when running as root, else explains how ($2: what
# it is for).
apt_install() {
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        say "installing $1 (apt)"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$1" >/dev/null
    else
        echo "$2 missing: install it (Debian/Ubuntu: sudo apt-get install $1)." >&2
        return 1
    fi
}

# PostgreSQL server binaries for the embedded cluster (not needed with DATABASE_URL).
ensure_postgres() {
    [ -n "${DATABASE_URL:-}" ] && return 0
    have_pg_binaries && return 0
    apt_install postgresql "PostgreSQL server binaries (initdb, pg_ctl) are" ||
        { echo "Or set DATABASE_URL." >&2; return 1; }
}

# rustfmt and clippy for the test command's checks (rustup's default profile has both).
ensure_lint_tools() {
    if cargo fmt --version >/dev/null 2>&1 && cargo clippy --version >/dev/null 2>&1; then
        return 0
    fi
    if command -v rustup >/dev/null 2>&1; then
        say "installing rustfmt and clippy (rustup)"
        rustup component add rustfmt clippy && return 0
    fi
    echo "cargo fmt and cargo clippy are missing: install the rustfmt and clippy components." >&2
    return 1
}

# Debian's chromium for the browser tests (downloading a browser is not needed).
ensure_chromium() {
    command -v chromium >/dev/null 2>&1 && return 0
    apt_install chromium "chromium is"
}

# Starts `squatwatch up` (binary $1) on a fresh data folder $2/data at 127.0.0.1:$3,
# without the demo or the default model, its log in $2/up.log; sets up_pid and waits
# until it is ready. Extra environment for it comes from the caller's `env` prefix.
start_test_up() {
    local bin=$1 work=$2 port=$3
    SQUATWATCH_NO_DEMO=true SQUATWATCH_NO_DEFAULT_MODEL=true \
        "$bin" up --data-dir "$work/data" --bind "127.0.0.1:$port" --workers 1 >"$work/up.log" 2>&1 &
    up_pid=$!
    for _ in $(seq 1 240); do
        curl -fs "http://127.0.0.1:$port/readyz" >/dev/null 2>&1 && return 0
        kill -0 "$up_pid" 2>/dev/null || { cat "$work/up.log" >&2; return 1; }
        sleep 0.5
    done
    echo "squatwatch up did not become ready; its log:" >&2
    tail -30 "$work/up.log" >&2
    return 1
}

# Stops what start_test_up started and removes $1 (and a cluster kept outside it).
stop_test_up() {
    local work=$1
    if [ -n "${up_pid:-}" ]; then kill "$up_pid" 2>/dev/null && wait "$up_pid" 2>/dev/null || true; fi
    if [ -f "$work/data/pg/LOCATION" ]; then rm -rf "$(cat "$work/data/pg/LOCATION")"; fi
    rm -rf "$work"
}
