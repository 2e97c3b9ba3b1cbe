# One edge box per cell. Copy to inventory.yml and fill in the addresses; variables are the role's
# (roles/pinspect/defaults/main.yml). Check with: ansible-inventory -i inventory.yml --graph
pinspect:
  vars:
    ansible_user: admin                   # a sudoer on the boxes (the role becomes root, bundles run as pinspect)
    pinspect_wheelhouses: "{{ playbook_dir }}/wheelhouse"   # x86_64/ and aarch64/, from deploy/wheelhouse.sh
    pinspect_extras: device,oak
    pinspect_trusted_keys:
      - 5b6a3e49506a3cca7f12ca9a6f5e07baa36984c95f644bde3251476c5c3ad183   # the plant's bundle key (pinspect-setup keygen)
    pinspect_web_host: 0.0.0.0            # Prometheus scrapes /metrics from the monitoring host ...
    pinspect_read_allow: [10.20.0.10]     # ... which must get through the unit's IP filter
    pinspect_camera:
      source: depthai
      depthai: {device: "", socket: CAM_A, focus: 130, exposure_us: 4000}
  children:
    line_a:
      vars:
        pinspect_recipes:
          - {number: 1, part: led5mm}
          - {number: 2, part: header_1x4}
      hosts:
        cell-01: {ansible_host: 10.20.1.11, pinspect_modbus_host: 10.20.1.11, pinspect_plc_addresses: [10.20.1.5]}
        cell-02: {ansible_host: 10.20.2.11, pinspect_modbus_host: 10.20.2.11, pinspect_plc_addresses: [10.20.2.5]}
    line_b:   # Raspberry Pi 5 class boxes: the aarch64 wheelhouse is picked by their architecture
      vars:
        pinspect_recipes:
          - {number: 1, part: de9}
      hosts:
        cell-11: {ansible_host: 10.20.11.11, pinspect_modbus_host: 10.20.11.11, pinspect_plc_addresses: [10.20.11.5]}
pinspect_monitoring:   # the Prometheus host: monitoring.yml writes its targets file from the group above
  hosts:
    monitor-01: {ansible_host: 10.20.0.10}
