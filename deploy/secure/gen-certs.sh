#!/usr/bin/env bash
# Make a throwaway certificate authority and one certificate per convoy role, for TLS / mTLS.
#
#   deploy/secure/gen-certs.sh OUT_DIR [NAME ...]
#
# NAME defaults to: router ground robot-L robot-F1. Each becomes OUT_DIR/NAME.pem (certificate)
# and OUT_DIR/NAME-key.pem (private key) with subject CN=NAME and SubjectAltName
# DNS:localhost, DNS:NAME, IP:127.0.0.1 (add real host names with CONVOY_SAN="DNS:base.local,...").
# OUT_DIR/ca.pem is the CA certificate every process trusts; OUT_DIR/ca-key.pem signs new ones
# (keep it offline on a real fleet). Keys are never committed: OUT_DIR must be outside the repo or
# ignored. Certificates are valid for CONVOY_CERT_DAYS days (default 30).
#
# The CN is what the router's ACL matches (deploy/secure/router-acl.json5, `cert_common_names`),
# so name robot certificates robot-<id> and the ground station's `ground`.
set -euo pipefail
if [ $# -lt 1 ]; then
  echo "usage: $0 OUT_DIR [NAME ...]" >&2
  exit 2
fi
if ! command -v openssl >/dev/null 2>&1; then
  echo "$0: openssl not found (Debian/Ubuntu: apt-get install openssl)" >&2
  exit 3
fi
out="$1"
shift
names=("$@")
if [ ${#names[@]} -eq 0 ]; then
  names=(router ground robot-L robot-F1)
fi
days="${CONVOY_CERT_DAYS:-30}"
mkdir -p "$out"
umask 077
if [ ! -f "$out/ca.pem" ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days "$days" \
    -subj "/CN=convoy-ca" -keyout "$out/ca-key.pem" -out "$out/ca.pem" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    2>/dev/null
fi
for name in "${names[@]}"; do
  if ! [[ "$name" =~ ^[A-Za-z0-9._-]+$ ]]; then
    echo "$0: certificate name $name must be letters, digits, . _ -" >&2
    exit 2
  fi
  san="DNS:localhost,DNS:$name,IP:127.0.0.1${CONVOY_SAN:+,$CONVOY_SAN}"
  ext="$out/$name.ext"
  printf '%s\n' "basicConstraints=CA:FALSE" "keyUsage=critical,digitalSignature,keyEncipherment" \
    "extendedKeyUsage=serverAuth,clientAuth" "subjectAltName=$san" >"$ext"
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$name" \
    -keyout "$out/$name-key.pem.tmp" -out "$out/$name.csr" 2>/dev/null
  # rustls (zenoh's TLS) wants PKCS#8 private keys.
  openssl pkcs8 -topk8 -nocrypt -in "$out/$name-key.pem.tmp" -out "$out/$name-key.pem"
  rm -f "$out/$name-key.pem.tmp"
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
    -CAcreateserial -days "$days" -extfile "$ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$out/$name.csr" "$ext"
done
chmod 644 "$out"/*.pem
chmod 600 "$out"/*-key.pem
echo "certificates in $out: ca.pem ${names[*]/%/.pem}"
