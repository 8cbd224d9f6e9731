#!/bin/sh
# Make the secure profile's credentials in deploy/zenoh/secure/certs/ with openssl:
#   a certificate authority (ca.pem, ca.key — keep ca.key off the robots),
#   the hub's TLS server certificate (hub.pem/hub.key; valid for 127.0.0.1, localhost and
#   every ADDRESS given: the addresses clients dial),
#   one client certificate per identity, its common name the identity (CN=controller, …),
#   one random password per identity (<identity>.password) and the hub's dictionary of
#   them (passwords.txt).
# Usage: deploy/zenoh/secure/make-certs.sh [ADDRESS …]     e.g. … make-certs.sh 192.168.1.20
# Running it again replaces everything (and invalidates the old certificates).
set -eu
here="$(cd "$(dirname "$0")" && pwd)"
out="$here/certs"
identities="supervisor simulator camera features controller recorder replay operator ros2 ros2_camera ros2_robot opencv_camera"
days=825

mkdir -p "$out"
cd "$out"
rm -f ./*.pem ./*.key ./*.csr ./*.password ./*.srl passwords.txt
umask 077

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1.key" 2>/dev/null; }

key ca
openssl req -x509 -new -key ca.key -sha256 -days "$days" -subj "/CN=vservo-ca" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -out ca.pem

san="IP:127.0.0.1,DNS:localhost"
for address in "$@"; do
  case "$address" in
    *[!0-9.]*) san="$san,DNS:$address" ;;
    *) san="$san,IP:$address" ;;
  esac
done

sign() { # name common-name extended-key-usage [subject-alt-names]
  key "$1"
  openssl req -new -key "$1.key" -subj "/CN=$2" -out "$1.csr"
  {
    echo "basicConstraints=CA:FALSE"
    echo "keyUsage=critical,digitalSignature"
    echo "extendedKeyUsage=$3"
    if [ -n "${4:-}" ]; then echo "subjectAltName=$4"; fi
  } > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -sha256 \
    -days "$days" -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}

sign hub hub serverAuth "$san"
: > passwords.txt
for id in $identities; do
  sign "$id" "$id" clientAuth
  openssl rand -hex 24 > "$id.password"
  printf '%s:%s\n' "$id" "$(cat "$id.password")" >> passwords.txt
done
rm -f ca.srl
chmod 644 ./*.pem
echo "credentials in $out (hub valid for $san)"
