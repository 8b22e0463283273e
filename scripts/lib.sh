# Shared by the scripts: install what the project needs when it is missing.

say() { printf '==> %s\n' "$*" >&2; }

have_pg_binaries() {
    command -v initdb >/dev/null 2>&1 || ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1
}

# PostgreSQL server binaries for the embedded cluster (not needed with DATABASE_URL).
ensure_postgres() {
    [ -n "${DATABASE_URL:-}" ] && return 0
    have_pg_binaries && return 0
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        say "installing PostgreSQL server binaries (apt)"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null
    else
        echo "PostgreSQL server binaries (initdb, pg_ctl) are missing." >&2
        echo "Install them (Debian/Ubuntu: sudo apt-get install postgresql) or set DATABASE_URL." >&2
        return 1
    fi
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
