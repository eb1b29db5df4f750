#!/usr/bin/env bash
# The secrets deploy/compose.yaml and deploy/k8s/ mount at /etc/gcrl/secrets, made fresh:
#   bash deploy/make_secrets.sh DIR [NAME ...]
# DIR (made mode 0700) gets
#   zenoh_password    a random password (every learner / detector / actor presents it)
#   zenoh_users       the router's accepted pairs: "gcrl:<that password>"
#   tls_ca.pem        a new CA's certificate (every process trusts it)
#   tls_router.pem    the router's certificate, signed by that CA, for DNS:gcrl-router and the
#   tls_router.key    NAMEs given (DNS names or IP addresses actors outside the cluster dial)
# and DIR/ca-private/ca.key, the CA's key, which no container gets: keep it to sign new
# certificates, or delete it. The files are readable by all (mode 0644) inside the 0700
# directory, so the containers' non-root user can read them where compose bind-mounts them.
# Then, for Kubernetes (subdirectories are skipped):
#   kubectl create secret generic gcrl-secrets --from-file=DIR
set -euo pipefail
dir="${1:?usage: make_secrets.sh DIR [NAME ...]}"
shift
command -v openssl >/dev/null || { echo "make_secrets.sh: needs the openssl command" >&2; exit 3; }
mkdir -p "$dir/ca-private"
chmod 0700 "$dir" "$dir/ca-private"
san="DNS:gcrl-router"
for name in "$@"; do
    if [[ "$name" =~ ^[0-9.]+$ || "$name" == *:* ]]; then san="$san,IP:$name"; else san="$san,DNS:$name"; fi
done
umask 077
openssl rand -hex 24 > "$dir/zenoh_password"
printf 'gcrl:%s\n' "$(cat "$dir/zenoh_password")" > "$dir/zenoh_users"
openssl req -x509 -newkey rsa:3072 -nodes -days 825 -subj "/CN=gcrl Zenoh CA" \
    -keyout "$dir/ca-private/ca.key" -out "$dir/tls_ca.pem" 2>/dev/null
openssl req -newkey rsa:3072 -nodes -subj "/CN=gcrl-router" \
    -keyout "$dir/tls_router.key" -out "$dir/ca-private/router.csr" 2>/dev/null
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n' \
    "$san" > "$dir/ca-private/router.ext"
openssl x509 -req -in "$dir/ca-private/router.csr" -CA "$dir/tls_ca.pem" -CAkey "$dir/ca-private/ca.key" \
    -CAcreateserial -CAserial "$dir/ca-private/ca.srl" -days 825 -extfile "$dir/ca-private/router.ext" -out "$dir/tls_router.pem" 2>/dev/null
chmod 0644 "$dir"/zenoh_password "$dir"/zenoh_users "$dir"/tls_*
echo "secrets in $dir (router certificate for $san)"
