# The Prometheus targets file (deploy/monitoring/prometheus.yml's file_sd) from the inventory: one
# target per box of `pinspect`, labelled with its cell (inventory name) and line (its first group).
#
#   ansible-playbook -i inventory.yml monitoring.yml [-e prometheus_targets_file=/etc/prometheus/pinspect-targets.yml]
- name: Point Prometheus at every cell
  hosts: pinspect_monitoring
  gather_facts: false
  vars:
    prometheus_targets_file: /etc/prometheus/pinspect-targets.yml
  tasks:
    - name: Write the targets file
      ansible.builtin.copy:
        dest: "{{ prometheus_targets_file }}"
        mode: "0644"
        content: |
          # Written by deploy/ansible/monitoring.yml from the inventory's pinspect group: edit the inventory
          {% set targets = [] %}
          {% for cell in groups['pinspect'] %}
          {%   set box = hostvars[cell] %}
          {%   set line = (box.group_names | reject('equalto', 'pinspect') | first | default('pinspect')) %}
          {%   set _ = targets.append({'targets': [(box.ansible_host | default(cell)) ~ ':' ~ (box.pinspect_web_port | default(8080))],
                                       'labels': {'cell': cell, 'line': line}}) %}
          {% endfor %}
          {{ targets | to_nice_yaml(indent=2, sort_keys=False) }}
