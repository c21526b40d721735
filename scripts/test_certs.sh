#!/usr/bin/env bash
# Throwaway certificates for the TLS tests (the broker's mqtts listeners, the valve webhook's
# https controller), made with `openssl` into DIR (created; kept if already complete):
#
#   ca.pem ca.key                 a test CA (EC P-256, 10 years)
#   server.pem server.key         signed by it, for localhost and 127.0.0.1 (subjectAltName)
#   client.pem client.key         signed by it, a client certificate (extendedKeyUsage clientAuth)
#   other-ca.pem other-ca.key     a second, unrelated CA: the wrong one
#   other-client.pem other-client.key   a client certificate of the wrong CA
#
#   bash scripts/test_certs.sh DIR
set -euo pipefail
dir=${1:?usage: $0 DIR}
mkdir -p "$dir"
cd "$dir"
[ -f other-client.pem ] && [ -f client.pem ] && [ -f server.pem ] && exit 0
if ! command -v openssl >/dev/null; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >&2
  apt-get install -y -qq openssl >/dev/null
fi
ca() { # NAME CN
  openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -sha256 -days 3650 \
    -keyout "$1.key" -out "$1.pem" -subj "/O=impactometer tests/CN=$2" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    2>/dev/null
}
leaf() { # NAME CA CN EXTENSIONS
  openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -sha256 \
    -keyout "$1.key" -out "$1.csr" -subj "/O=impactometer tests/CN=$3" 2>/dev/null
  printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" "$4" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA "$2.pem" -CAkey "$2.key" -set_serial "0x$(openssl rand -hex 8)" \
    -days 3650 -sha256 -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
ca ca "impactometer test CA"
ca other-ca "another CA"
leaf server ca localhost "extendedKeyUsage=serverAuth
subjectAltName=DNS:localhost,IP:127.0.0.1"
leaf client ca impactometer "extendedKeyUsage=clientAuth"
leaf other-client other-ca impactometer "extendedKeyUsage=clientAuth"
chmod 0644 ./*.pem; chmod 0600 ./*.key
