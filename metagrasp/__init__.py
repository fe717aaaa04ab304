"""The ``metagrasp`` command: wires the verbs that mgdata, mgmodel and mgrobot each own."""
