# Roll a signed bundle out to every box whose recipes use its part: a canary first, then the rest in
# batches. Each box measures the old and the new version over pinspect_rollout_cycles cycles from its
# /metrics; where the new one rejects more (or READY drops) the box rolls back and the roll-out stops.
#
#   ansible-playbook -i inventory.yml rollout.yml -e pinspect_bundle=led5mm-4.pinb [-e '{"rollout_batches": [1, 3, "50%"]}']
- name: Choose the boxes that use the bundle's part
  hosts: pinspect
  gather_facts: false
  tasks:
    - name: Select them
      ansible.builtin.include_role:
        name: pinspect
        tasks_from: select.yml

- name: Roll the bundle out, canary first
  # in the inventory's order (the group alone lists the boxes in the order their selection finished:
  # the canary changed from run to run)
  hosts: "pinspect:&pinspect_rollout"
  gather_facts: false
  serial: "{{ rollout_batches | default([1, '50%']) }}"
  max_fail_percentage: 0
  tasks:
    - name: Roll out on this batch
      ansible.builtin.include_role:
        name: pinspect
        tasks_from: rollout.yml
