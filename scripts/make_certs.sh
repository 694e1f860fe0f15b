#!/usr/bin/env bash
# Certificates for Zenoh TLS / mTLS between the robot host and a remote GPU host.
#
#   scripts/make_certs.sh [OUT_DIR] [ROUTER_NAMES]
#
# OUT_DIR       where to write (default: certs/); keep it out of version control (.gitignore
#               ignores certs/, *-key.pem and usrpwd.txt anywhere in the tree).
# ROUTER_NAMES  comma-separated names and IPs the router is reached by; they go into the router
#               certificate's subjectAltName (default: robot-host,localhost,127.0.0.1).
#               An entry that parses as an IPv4/IPv6 address becomes an IP SAN, others DNS SANs.
#
# Writes (all PEM; private keys mode 600):
#   ca.pem, ca-key.pem                  the local certificate authority
#   router.pem, router-key.pem          the router's server certificate (CN lago-router, SANs above)
#   client-<name>.pem, -key.pem         client certificates, CN lago-<name>, for
#                                       robot_sim, inference, planner, refiner, status, and
#                                       operator (`lago clear-fault`)
#   rogue-ca.pem, rogue-ca-key.pem      ANOTHER authority, not trusted by the router
#   rogue-client.pem, -key.pem          a client certificate signed by the other authority
#                                       (CN lago-inference: right name, wrong issuer)
#   usrpwd.txt                          a Zenoh user/password dictionary (user:password per
#                                       line) with random passwords for the same users
# Existing files are kept (re-running only adds what is missing); delete OUT_DIR to start over.
set -euo pipefail

OUT=${1:-certs}
NAMES=${2:-robot-host,localhost,127.0.0.1}
DAYS=${LAGO_CERT_DAYS:-825}
CLIENTS=(robot_sim inference planner refiner status operator)

command -v openssl >/dev/null || { echo "make_certs.sh: openssl not found" >&2; exit 1; }
mkdir -p "$OUT"
umask 077

san=""
IFS=',' read -ra parts <<<"$NAMES"
for n in "${parts[@]}"; do
  n=${n// /}
  [ -z "$n" ] && continue
  if [[ $n =~ ^[0-9]+\.[0-9]+\.[0-9]+\.[0-9]+$ || $n == *:* ]]; then
    san+="IP:$n,"
  else
    san+="DNS:$n,"
  fi
done
san=${san%,}
[ -n "$san" ] || { echo "make_certs.sh: ROUTER_NAMES is empty" >&2; exit 2; }

new_ca() {  # $1 = file stem, $2 = CN
  [ -f "$OUT/$1.pem" ] && return 0
  openssl req -x509 -newkey rsa:2048 -nodes -sha256 -days "$DAYS" \
    -keyout "$OUT/$1-key.pem" -out "$OUT/$1.pem" -subj "/O=LAGO/CN=$2" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
}

new_leaf() {  # $1 = file stem, $2 = CN, $3 = CA stem, $4 = extendedKeyUsage, $5 = subjectAltName
  [ -f "$OUT/$1.pem" ] && return 0
  local ext
  ext=$(mktemp)
  {
    echo "basicConstraints=critical,CA:FALSE"
    echo "keyUsage=critical,digitalSignature,keyEncipherment"
    echo "extendedKeyUsage=$4"
    echo "subjectAltName=$5"
  } >"$ext"
  openssl req -newkey rsa:2048 -nodes -sha256 -keyout "$OUT/$1-key.pem" -out "$OUT/$1.csr" \
    -subj "/O=LAGO/CN=$2" 2>/dev/null
  openssl x509 -req -in "$OUT/$1.csr" -CA "$OUT/$3.pem" -CAkey "$OUT/$3-key.pem" -CAcreateserial \
    -days "$DAYS" -sha256 -extfile "$ext" -out "$OUT/$1.pem" 2>/dev/null
  rm -f "$OUT/$1.csr" "$ext"
}

new_ca ca "LAGO local CA"
new_leaf router lago-router ca serverAuth "$san"
for c in "${CLIENTS[@]}"; do
  new_leaf "client-$c" "lago-$c" ca clientAuth "DNS:lago-$c"
done
new_ca rogue-ca "Some other CA"
new_leaf rogue-client lago-inference rogue-ca clientAuth "DNS:lago-inference"

# add a random password for every user the dictionary lacks (an older one may predate operator)
touch "$OUT/usrpwd.txt"
for c in "${CLIENTS[@]}"; do
  grep -q "^$c:" "$OUT/usrpwd.txt" || echo "$c:$(openssl rand -hex 16)" >>"$OUT/usrpwd.txt"
done
rm -f "$OUT"/*.srl
chmod 644 "$OUT"/*.pem
chmod 600 "$OUT"/*-key.pem "$OUT/usrpwd.txt"

openssl verify -CAfile "$OUT/ca.pem" "$OUT/router.pem" >/dev/null
echo "certificates in $OUT (router SANs: $san)"
