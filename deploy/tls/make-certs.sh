#!/usr/bin/env bash
# A private CA and certificates for a pbrl run over zenoh TLS (openssl).
# Usage: deploy/tls/make-certs.sh ROUTER_NAME_OR_IP [OUT_DIR]   (OUT_DIR default deploy/tls/certs)
# Copy ca.pem, client.pem and client-key.pem to every host; router.pem and router-key.pem to the
# router's host only. Keep ca-key.pem offline: whoever has it can admit hosts to the run.
set -euo pipefail
NAME=${1:?usage: make-certs.sh ROUTER_NAME_OR_IP [OUT_DIR]}
OUT=${2:-deploy/tls/certs}
mkdir -p "$OUT" && cd "$OUT"
if [[ $NAME =~ ^[0-9.]+$ ]]; then SAN="IP:$NAME"; else SAN="DNS:$NAME"; fi
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 825 \
  -keyout ca-key.pem -out ca.pem -subj "/CN=pbrl run CA" 2>/dev/null
issue() {  # name subject san usage
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -keyout "$1-key.pem" \
    -out "$1.csr" -subj "/CN=$2" 2>/dev/null
  printf "subjectAltName=%s\nextendedKeyUsage=%s\n" "$3" "$4" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days 825 \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
issue router "$NAME" "$SAN" serverAuth
issue client "pbrl client" "DNS:pbrl-client" clientAuth
chmod 600 ./*-key.pem
echo "certificates in $OUT: ca.pem, router.pem/router-key.pem (router host), client.pem/client-key.pem (all hosts)"
