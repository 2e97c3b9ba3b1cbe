# Role pinspect: what a cell's box gets. Set these per host or group in the inventory
# (deploy/ansible/inventory.example.yml); lengths, angles and times as in deploy/pinspect.example.yaml.

# --- the install (deploy/install.sh on the box, from the offline wheelhouse) ---
# Wheelhouses on the controller, one folder per CPU: WHEELHOUSES/x86_64, WHEELHOUSES/aarch64, each built
# with deploy/wheelhouse.sh --arch ARCH; the box's folder is picked by its architecture fact.
pinspect_wheelhouses: "{{ playbook_dir }}/wheelhouse"
pinspect_extras: device            # device, or device,oak for a USB/PoE OAK camera
pinspect_journald: false           # log to journald through Debian's python3-systemd
pinspect_prefix: /opt/pinspect
# A staging root instead of the box's / (install.sh --destdir): the tests' boxes, or an image build.
pinspect_destdir: ""
# systemd on a real box; start-stop-daemon where no systemd runs (a container, the tests' staging roots):
# the daemon then runs from the staging root with a pid file and a log under its state folder.
pinspect_service_manager: systemd
pinspect_user: pinspect            # the daemon's user: bundle commands run as it (systemd boxes)

# --- the device config (/etc/pinspect/pinspect.yaml), validated on the box before the daemon restarts ---
pinspect_modbus_host: 0.0.0.0      # the cell network interface's address
pinspect_modbus_port: 502
pinspect_plc_addresses: []         # the cell's PLC(s): modbus.write_allow, and the unit's IP filter
pinspect_write_allow: "{{ ['127.0.0.1', '::1'] + pinspect_plc_addresses }}"
pinspect_read_allow: []            # HMI, SCADA and the Prometheus server (it scrapes /metrics)
pinspect_camera: {source: depthai}
pinspect_recipes: []               # [{number: 1, part: led5mm}, ...]
pinspect_startup_recipe: 1
pinspect_trusted_keys: []          # ed25519 public keys (hex) that sign this plant's bundles
pinspect_web_host: 127.0.0.1       # 0.0.0.0 when Prometheus scrapes from another host (add it to read_allow)
pinspect_web_port: 8080
pinspect_state_dir: "{{ pinspect_destdir }}/var/lib/pinspect"
pinspect_config_extra: {}          # any further config keys (timeouts, teach, web.token, ...), merged in

# --- bundle roll-out (rollout.yml) ---
pinspect_rollout_cycles: 20        # cycles measured before and after the activation, per box
pinspect_rollout_max_reject_increase: 0.02  # reject rate (0..1) the new version may add before it is rolled back
pinspect_rollout_timeout_s: 600    # at most this long waiting for each window's cycles
pinspect_rollout_ready_timeout_s: 30  # ... and for READY after them (it is off during each cycle)
