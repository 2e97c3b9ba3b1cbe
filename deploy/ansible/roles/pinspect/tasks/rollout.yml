# One box of a roll-out batch: install the signed bundle (the box verifies it), measure
# pinspect_rollout_cycles cycles of the old version and as many of the new one from /metrics, and roll
# back and fail the box (which stops the roll-out: max_fail_percentage 0) where the new one rejects more
# or the box is not READY. A box already running that version changes nothing.
- name: The box's bundle store
  ansible.builtin.command:
    argv: "{{ _pinspect_cli + ['bundle', 'list', '--config', _pinspect_config, '--json'] }}"
  become: "{{ _pinspect_systemd }}"
  become_user: "{{ pinspect_user }}"
  register: _pinspect_store
  changed_when: false

- name: Where the part stands
  ansible.builtin.set_fact:
    _pinspect_part: "{{ (_pinspect_store.stdout | from_json).parts | selectattr('part', 'equalto', pinspect_new.part) | first | default({}) }}"

- name: Roll out
  when: _pinspect_part.active | default(none) != pinspect_new.version
  block:
    - name: Copy the bundle to the box
      ansible.builtin.copy:
        src: "{{ pinspect_bundle }}"
        dest: "{{ pinspect_state_dir }}/incoming/"
        mode: "0640"
        owner: "{{ pinspect_user if _pinspect_systemd else omit }}"
      become: "{{ _pinspect_systemd }}"

    - name: Install it (verified against the box's trusted keys; not active yet)
      ansible.builtin.command:
        argv: "{{ _pinspect_cli + ['bundle', 'install', pinspect_state_dir + '/incoming/' + pinspect_bundle | basename,
                                    '--config', _pinspect_config, '--json'] }}"
      become: "{{ _pinspect_systemd }}"
      become_user: "{{ pinspect_user }}"
      when: pinspect_new.version not in _pinspect_part.versions | default([]) | map(attribute='version')

    - name: "Measure the old version: {{ pinspect_rollout_cycles }} cycles"
      ansible.builtin.include_tasks: window.yml
      vars:
        _pinspect_version: "{{ _pinspect_part.active }}"
      when: _pinspect_part.active is defined

    - name: Keep the old version's window (none on a box new to the part)
      ansible.builtin.set_fact:
        _pinspect_old: "{{ _pinspect_window if _pinspect_part.active is defined else {'cycles': 0, 'rejects': 0, 'reject_rate': 0.0} }}"

    - name: Activate the new version (the daemon takes it before its next trigger)
      ansible.builtin.command:
        argv: "{{ _pinspect_cli + ['bundle', 'activate', pinspect_new.part, pinspect_new.version | string,
                                    '--config', _pinspect_config, '--json'] }}"
      become: "{{ _pinspect_systemd }}"
      become_user: "{{ pinspect_user }}"

    - name: "Measure the new version: {{ pinspect_rollout_cycles }} cycles"
      ansible.builtin.include_tasks: window.yml
      vars:
        _pinspect_version: "{{ pinspect_new.version }}"

    - name: Compare
      ansible.builtin.set_fact:
        _pinspect_verdict: >-
          {{ pinspect_new.part }} v{{ pinspect_new.version }}: {{ _pinspect_window.rejects }} of
          {{ _pinspect_window.cycles }} cycles rejected, {{ 'READY' if _pinspect_window.ready else 'never READY' }};
          {{ ('v' ~ _pinspect_part.active ~ ' before: ' ~ _pinspect_old.rejects ~ ' of ' ~ _pinspect_old.cycles)
             if _pinspect_part.active is defined else 'new to this box' }}
        _pinspect_worse: >-
          {{ not _pinspect_window.ready
             or _pinspect_window.reject_rate > _pinspect_old.reject_rate + pinspect_rollout_max_reject_increase | float }}

    - name: Roll back where it got worse
      ansible.builtin.command:
        argv: "{{ _pinspect_cli + ['bundle', 'rollback', pinspect_new.part, '--config', _pinspect_config, '--json'] }}"
      become: "{{ _pinspect_systemd }}"
      become_user: "{{ pinspect_user }}"
      when: _pinspect_worse | bool and _pinspect_part.active is defined

    - name: Stop the roll-out where it got worse
      ansible.builtin.fail:
        msg: >-
          {{ _pinspect_verdict }}: worse, {{ ('rolled back to v' ~ _pinspect_part.active) if _pinspect_part.active is defined
          else 'no older version to go back to' }}; the roll-out stops here
      when: _pinspect_worse | bool

    - name: Report
      ansible.builtin.debug:
        msg: "{{ _pinspect_verdict }}: kept"
