#!/usr/bin/env bash
# A private CA and one certificate per process for zenoh mutual TLS (dvf acl --tls-dir DIR).
#   deploy/gen-certs.sh [--force] OUT_DIR [NAMES...]   (default names: router orchestrator plant D0 D1 D2 D3)
# Writes OUT_DIR/ca.pem, ca.key and NAME.pem, NAME.key (EC P-256, keys mode 600). Each cert has
# CN=NAME (the router's ACL matches it) and SANs DNS:NAME, DNS:localhost, IP:127.0.0.1, so the
# router's cert verifies both as tls/router:7447 in compose and as tls/127.0.0.1:PORT on loopback.
# Env: DAYS (certs, default 825), CA_DAYS (default 3650), EXTRA_SAN (more SANs for every cert, e.g.
# EXTRA_SAN=DNS:r.example.org,IP:10.0.0.5 when clients connect to the router by that name or address).
set -euo pipefail

force=0
if [[ ${1:-} == --force ]]; then force=1; shift; fi
if [[ $# -lt 1 || ${1:-} == -* ]]; then
  echo "usage: $0 [--force] OUT_DIR [NAMES...]" >&2
  exit 2
fi
out=$1; shift
names=("$@")
[[ ${#names[@]} -gt 0 ]] || names=(router orchestrator plant D0 D1 D2 D3)
DAYS=${DAYS:-825}
CA_DAYS=${CA_DAYS:-3650}

command -v openssl >/dev/null || { echo "$0: openssl is not installed (apt-get install openssl)" >&2; exit 1; }
for n in "${names[@]}"; do
  # The name goes into a DNS SAN and a file name: keep it to what both accept.
  [[ $n =~ ^[A-Za-z0-9][A-Za-z0-9.-]*$ && $n != ca ]] || { echo "$0: bad name '$n' (letters, digits, . and -; not ca)" >&2; exit 2; }
done
if [[ -e $out/ca.pem && $force -eq 0 ]]; then
  echo "$0: $out/ca.pem exists; pass --force for a new CA (then re-issue every certificate: the old CA's stop working)" >&2
  exit 1
fi

mkdir -p "$out"
umask 077  # keys are created private, not chmod-ed after the fact
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

openssl ecparam -name prime256v1 -genkey -noout -out "$tmp/ca.key" 2>/dev/null
openssl pkcs8 -topk8 -nocrypt -in "$tmp/ca.key" -out "$out/ca.key"
openssl req -new -x509 -key "$out/ca.key" -out "$out/ca.pem" -days "$CA_DAYS" -subj "/CN=dvf-ca" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null

for n in "${names[@]}"; do
  openssl ecparam -name prime256v1 -genkey -noout -out "$tmp/$n.ec" 2>/dev/null
  openssl pkcs8 -topk8 -nocrypt -in "$tmp/$n.ec" -out "$out/$n.key"
  openssl req -new -key "$out/$n.key" -subj "/CN=$n" -out "$tmp/$n.csr" 2>/dev/null
  # rustls (webpki) rejects a leaf marked CA:TRUE, and checks extendedKeyUsage per side: every
  # process is a TLS client of the router and the router a server, so give both usages.
  cat >"$tmp/$n.ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=DNS:$n,DNS:localhost,IP:127.0.0.1${EXTRA_SAN:+,$EXTRA_SAN}
EOF
  openssl x509 -req -in "$tmp/$n.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
    -CAserial "$tmp/ca.srl" -days "$DAYS" -extfile "$tmp/$n.ext" -out "$out/$n.pem" 2>/dev/null
done
chmod 600 "$out"/*.key
chmod 644 "$out"/*.pem
echo "wrote $out/ca.pem and ${#names[@]} certificates (${names[*]}), valid $DAYS days"
