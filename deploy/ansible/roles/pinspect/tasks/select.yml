# rollout.yml's first play: put every box whose recipes use the bundle's part into pinspect_rollout.
- name: Read the bundle's part and version
  ansible.builtin.set_fact:
    pinspect_new: "{{ lookup('pinspect_bundle', pinspect_bundle) }}"

- name: Select the boxes whose recipes use that part
  ansible.builtin.group_by:
    key: pinspect_rollout
  when: pinspect_new.part in pinspect_recipes | selectattr('part', 'defined') | map(attribute='part')
  changed_when: false
