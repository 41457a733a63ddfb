"""The human intervention actor (`flywheel teleop`, docs/TELEOP.md): a person drives a robot of the
cage from the terminal's keyboard (or a gamepad / SpaceMouse), for whole demonstrations or by taking
over from a policy and handing back; every step records who acted.

    keys.py       terminal bytes -> key names, the key map, cbreak mode that always restores the terminal
    joystick.py   gamepads and SpaceMice through /dev/input/js*
    control.py    keys -> actions (HumanControl) and the policy a person can take over (TeleopPolicy)
    display.py    the status line, MuJoCo's viewer window, live camera frames into Rerun
    service.py    the actor service around it: episode types by who acted, spool and bus as for any actor
    main.py       the command
"""
