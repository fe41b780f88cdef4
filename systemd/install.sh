#!/usr/bin/env bash
# Install cdpr-stack as systemd services on this host.
#   sudo systemd/install.sh pi|visionpc CONFIG.toml
# Creates the 'cdpr' user, a virtualenv in /opt/cdpr/venv with this checkout installed, copies the robot
# description to /etc/cdpr/robot.toml (with the config's zenoh/ directory next to it), installs the units
# and enables the host's target. Re-running it upgrades in place.
set -euo pipefail
host=${1:?usage: install.sh pi|visionpc CONFIG.toml}
config=${2:?usage: install.sh pi|visionpc CONFIG.toml}
case "$host" in pi|visionpc) ;; *) echo "host must be pi or visionpc" >&2; exit 2;; esac
[ -f "$config" ] || { echo "no such config: $config" >&2; exit 2; }
here=$(cd "$(dirname "$0")/.." && pwd)
id cdpr >/dev/null 2>&1 || useradd --system --home /opt/cdpr --shell /usr/sbin/nologin cdpr
for g in dialout i2c input; do getent group "$g" >/dev/null && usermod -aG "$g" cdpr || true; done
install -d -o cdpr -g cdpr /opt/cdpr /etc/cdpr
python3 -m venv /opt/cdpr/venv
extras=all
/opt/cdpr/venv/bin/pip install -q "$here[$extras]"
install -m 0644 "$config" /etc/cdpr/robot.toml
cp -r "$(dirname "$config")/zenoh" /etc/cdpr/
/opt/cdpr/venv/bin/cdpr workspace --config /etc/cdpr/robot.toml --grid 3 --json /dev/null >/dev/null  # validates
# [services.realtime].cpu_dma_latency_us needs write access to the PM QoS device: give it to the cdpr group
echo 'KERNEL=="cpu_dma_latency", GROUP="cdpr", MODE="0660"' > /etc/udev/rules.d/90-cdpr-cpu-latency.rules
udevadm control --reload-rules 2>/dev/null && udevadm trigger --name-match=cpu_dma_latency 2>/dev/null || true
install -m 0644 "$here"/systemd/cdpr-*.service "$here"/systemd/cdpr-*.target /etc/systemd/system/
systemctl daemon-reload
systemctl enable --now "cdpr-$host.target"
echo "cdpr-$host.target enabled; logs: journalctl -u 'cdpr-*' -f"
