#!/usr/bin/env bash
# A throwaway PostgreSQL server for the impact record's tests, from Debian's `postgresql`
# package (installed when missing): a new cluster in a temporary folder, on loopback, with a
# database and a user for the tests. Prints the URL to put in IMPACTOMETER_TEST_POSTGRES_URL.
#
#   url=$(bash scripts/postgres_test_server.sh)     # start; prints the URL
#   bash scripts/postgres_test_server.sh stop        # stop and remove it
#
# The server runs as the `postgres` user (it refuses root). Port: PGTEST_PORT (54329).
set -euo pipefail
port=${PGTEST_PORT:-54329}
dir=${PGTEST_DIR:-/tmp/impactometer-pgtest}
if [ "${1:-}" = "stop" ]; then
  bin=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -1)
  [ -d "$dir/data" ] && su postgres -c "$bin/pg_ctl -D $dir/data -m fast stop" >/dev/null 2>&1 || true
  rm -rf "$dir"
  exit 0
fi
if ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >&2
  apt-get install -y -qq postgresql >/dev/null
fi
bin=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -1)
run() {
  if [ "$(id -u)" = 0 ]; then su postgres -c "$*"; else bash -c "$*"; fi
}
if [ ! -f "$dir/data/PG_VERSION" ]; then
  rm -rf "$dir"
  mkdir -p "$dir"
  [ "$(id -u)" = 0 ] && chown postgres "$dir"
  run "$bin/initdb -D $dir/data -A trust -U postgres" >/dev/null
fi
# The server outlives its caller: it must not keep what the caller holds open (a test run's
# descriptors, the machine's `flock` on the build lock, which would block every build until the
# server stops). Every descriptor past stderr is closed before it starts.
for fd in $(ls /proc/$$/fd); do
  if [ "$fd" -gt 2 ]; then eval "exec $fd>&-" 2>/dev/null || true; fi
done
if ! run "$bin/pg_ctl -D $dir/data status" >/dev/null 2>&1; then
  run "$bin/pg_ctl -D $dir/data -l $dir/log -w -o '-p $port -k $dir -c listen_addresses=127.0.0.1' start" >/dev/null
fi
psql() { run "$bin/psql -h 127.0.0.1 -p $port -U postgres -tAc \"$1\""; }
[ "$(psql "SELECT 1 FROM pg_roles WHERE rolname='impactometer'")" = 1 ] ||
  psql "CREATE ROLE impactometer LOGIN PASSWORD 'impactometer'" >/dev/null
[ "$(psql "SELECT 1 FROM pg_database WHERE datname='impactometer_test'")" = 1 ] ||
  psql "CREATE DATABASE impactometer_test OWNER impactometer" >/dev/null
echo "postgres://impactometer:impactometer@127.0.0.1:$port/impactometer_test"
