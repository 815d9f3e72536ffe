#!/usr/bin/env bash
# Make the certificates of a hil site's Zenoh network (deploy/zenoh-router-tls.json5):
#
#   deploy/make-certs.sh DIR ROUTER-HOST NAME...
#
# writes into DIR a CA (ca.pem, ca-key.pem: keep the key offline), the router's certificate
# (router.pem, router-key.pem; its subject alternative names are ROUTER-HOST, localhost and
# 127.0.0.1) and one client certificate per NAME (NAME.pem, NAME-key.pem) whose common name is
# NAME. The router's access control matches these common names: "rig-<rig id>" for a rig daemon
# (it may publish and answer only under hil/<rig id>/**), "operator" for hil monitor, hil command
# and the dashboard's hosts (they may read everything and query the rigs' cmd/*).
# Keys are written 0600. Copy NAME.pem, NAME-key.pem and ca.pem to the machine that uses them.
set -euo pipefail
if [[ $# -lt 2 ]]; then
    echo "usage: $0 DIR ROUTER-HOST [NAME...]" >&2
    exit 2
fi
dir=$1
host=$2
shift 2
mkdir -p "$dir"
cd "$dir"
umask 077
if [[ ! -e ca.pem ]]; then
    openssl req -x509 -newkey rsa:3072 -nodes -keyout ca-key.pem -out ca.pem -days 3650 -subj "/CN=hil-ca" 2>/dev/null
fi
issue() { # NAME SUBJECT-ALT-NAMES
    openssl req -newkey rsa:3072 -nodes -keyout "$1-key.pem" -out "$1.csr" -subj "/CN=$1" 2>/dev/null
    printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\n' "$2" >"$1.ext"
    openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -out "$1.pem" -days 825 \
        -extfile "$1.ext" 2>/dev/null
    rm -f "$1.csr" "$1.ext"
    chmod 600 "$1-key.pem"
    echo "$dir/$1.pem (CN=$1)"
}
san="DNS:localhost,IP:127.0.0.1"
if [[ $host =~ ^[0-9.]+$ ]]; then san="IP:$host,$san"; else san="DNS:$host,$san"; fi
issue router "$san"
for name in "$@"; do
    issue "$name" "DNS:$name"
done
