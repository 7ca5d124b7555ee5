"""Control: the trial's state machine (:mod:`.controller`), the events that end a motion (:mod:`.events`), the
admittance law (:mod:`.admittance`), states and outcomes (:mod:`.states`), arm kinematics and IK (:mod:`.motion`)."""
