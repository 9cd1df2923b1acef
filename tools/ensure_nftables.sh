#!/usr/bin/env bash
# `gevbev demo --link` and the link study drop packets with nftables inside network
# namespaces. Installs it (Debian package nftables) when missing and we are root with apt-get;
# otherwise says what to do and goes on: only the radio-link features need it.
command -v nft > /dev/null && exit 0
if [[ $(id -u) -eq 0 ]] && command -v apt-get > /dev/null; then
  echo "gevbev setup: installing nftables (the radio link's packet loss) ..."
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q nftables > /dev/null \
    || { apt-get update -q > /dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q nftables > /dev/null; } \
    || echo "gevbev setup: apt-get install nftables failed; gevbev demo --link will not run" >&2
else
  echo "gevbev setup: nft not found; gevbev demo --link needs it (as root: apt-get install nftables)" >&2
fi
exit 0
