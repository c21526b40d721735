#!/usr/bin/env bash
# A throwaway MQTT broker for the broker entrance's tests, from Debian's `mosquitto` package
# (installed when missing): on loopback, with a password (user impactometer, password
# impactometer; anonymous clients refused). Prints the URL to put in IMPACTOMETER_TEST_MQTT_URL.
#
# Besides the plain listener, two TLS listeners with the same password, their certificates made
# by scripts/test_certs.sh into FOLDER/tls (a test CA, a server certificate for localhost and
# 127.0.0.1, a client certificate; a second CA, the wrong one):
# (the plain listener's URL in FOLDER/mqtt_url)
#   MQTTTEST_TLS_PORT (port + 1): TLS, the server's certificate only; URL in FOLDER/mqtts_url
#   MQTTTEST_MTLS_PORT (port + 2): TLS requiring a client certificate of the test CA (mutual
#   TLS); URL in FOLDER/mtls_url
#
#   url=$(bash scripts/mosquitto_test_server.sh)      # start; prints the URL
#   bash scripts/mosquitto_test_server.sh restart      # stop, then start on the same port
#   bash scripts/mosquitto_test_server.sh stop         # stop and remove it
#
# Port: MQTTTEST_PORT (18839); folder: MQTTTEST_DIR (/tmp/impactometer-mqtttest). A test that
# restarts its broker gives all three ports and the folder of its own.
set -euo pipefail
port=${MQTTTEST_PORT:-18839}
tls_port=${MQTTTEST_TLS_PORT:-$((port + 1))}
mtls_port=${MQTTTEST_MTLS_PORT:-$((port + 2))}
dir=${MQTTTEST_DIR:-/tmp/impactometer-mqtttest}
stop() {
  if [ -f "$dir/pid" ]; then
    pid=$(cat "$dir/pid")
    kill "$pid" 2>/dev/null || true
    for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.05; done
    rm -f "$dir/pid"
  fi
}
case "${1:-start}" in
  stop) stop; rm -rf "$dir"; exit 0 ;;
  restart) stop ;;
  start) ;;
  *) echo "usage: $0 [start|restart|stop]" >&2; exit 2 ;;
esac
if ! command -v mosquitto >/dev/null && [ ! -x /usr/sbin/mosquitto ]; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >&2
  apt-get install -y -qq mosquitto >/dev/null
fi
bin=$(command -v mosquitto || echo /usr/sbin/mosquitto)
mkdir -p "$dir"
if [ ! -f "$dir/passwd" ]; then
  : > "$dir/passwd"
  mosquitto_passwd -b "$dir/passwd" impactometer impactometer
  chmod 0700 "$dir/passwd"
fi
bash "$(dirname "$0")/test_certs.sh" "$dir/tls"
tls=$dir/tls
conf=$(cat <<CONF
per_listener_settings false
listener $port 127.0.0.1
listener $tls_port 127.0.0.1
cafile $tls/ca.pem
certfile $tls/server.pem
keyfile $tls/server.key
listener $mtls_port 127.0.0.1
cafile $tls/ca.pem
certfile $tls/server.pem
keyfile $tls/server.key
require_certificate true
allow_anonymous false
password_file $dir/passwd
pid_file $dir/pid
persistence false
log_dest file $dir/log
max_packet_size 1100000
max_queued_messages 100000
# Small messages that matter now: no Nagle delay towards the subscribers (the service, the
# controller); without it a decision waits for the delayed ACK, 40-80 ms on loopback.
set_tcp_nodelay true
CONF
)
[ "$(id -u)" = 0 ] && conf="$conf
user root"
# A broker running with another configuration (an older one of this script's) is restarted.
if [ -f "$dir/pid" ] && [ "$(cat "$dir/mosquitto.conf" 2>/dev/null)" != "$conf" ]; then stop; fi
printf '%s\n' "$conf" > "$dir/mosquitto.conf"
echo "mqtt://impactometer:impactometer@127.0.0.1:$port" > "$dir/mqtt_url"
echo "mqtts://impactometer:impactometer@127.0.0.1:$tls_port" > "$dir/mqtts_url"
echo "mqtts://impactometer:impactometer@localhost:$mtls_port" > "$dir/mtls_url"
# The broker outlives its caller: it must not keep what the caller holds open (a test run's
# descriptors, the machine's `flock` on the build lock). Every descriptor past stderr is closed
# before it starts.
for fd in $(ls /proc/$$/fd); do
  if [ "$fd" -gt 2 ]; then eval "exec $fd>&-" 2>/dev/null || true; fi
done
if ! { [ -f "$dir/pid" ] && kill -0 "$(cat "$dir/pid")" 2>/dev/null; }; then
  "$bin" -c "$dir/mosquitto.conf" -d
  for p in "$port" "$tls_port" "$mtls_port"; do
    for _ in $(seq 100); do
      (exec 3<>"/dev/tcp/127.0.0.1/$p") 2>/dev/null && break
      sleep 0.05
    done
  done
fi
echo "mqtt://impactometer:impactometer@127.0.0.1:$port"
