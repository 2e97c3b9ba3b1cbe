# Install or upgrade pinspect on every box of the inventory's `pinspect` group, from the offline
# wheelhouse, with its config, IP filter and unit; restarts a daemon only where something changed.
#
#   ansible-playbook -i inventory.yml install.yml [--limit cell-07]
- name: Install pinspect on the cells' boxes
  hosts: pinspect
  become: "{{ pinspect_service_manager | default('systemd') == 'systemd' }}"
  gather_facts: true
  gather_subset: [min]
  roles:
    - pinspect
