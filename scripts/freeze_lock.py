#!/usr/bin/env python3
"""Print name==version for every distribution pip installed into this interpreter's env.

`pip freeze` also lists the egg-info directories that ROS wheels carry inside them
(action_msgs, rclpy, ...): those are not on any index, so they are left out here.
"""

from importlib import metadata

pins = set()
for dist in metadata.distributions():
    if (dist.read_text('INSTALLER') or '').strip() != 'pip':
        continue
    name = dist.metadata['Name']
    if name.lower().replace('_', '-') in ('lb-consensus', 'lb-consensus-msgs', 'pip'):
        continue
    pins.add(f'{name}=={dist.version}')
print('\n'.join(sorted(pins, key=str.lower)))
