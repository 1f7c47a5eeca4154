"""cloudstudio.editor.session: mirror the leader's camera to remote viewers (DESIGN.md section 8).

Pure, I/O-free foundation: `codec` (wire messages), `machines` (shared effects, events, pose
ordering, clock estimate), `host_machine` / `viewer_machine` (protocol state machines), `package`
(scene packaging and safe unpacking). The networking that drives them is wired elsewhere.
"""
