<?xml version="1.0" encoding="UTF-8"?>
<!-- crossroad: centre junction C at (0,0); arm ends N, E, S, W at R = 6 m, where the arms meet the clockwise ring road. radius = junction turning radius [m]. -->
<nodes>
    <node id="C" x="0" y="0" type="priority" radius="1"/>
    <node id="N" x="0" y="6" type="priority" radius="1"/>
    <node id="E" x="6" y="0" type="priority" radius="1"/>
    <node id="S" x="0" y="-6" type="priority" radius="1"/>
    <node id="W" x="-6" y="0" type="priority" radius="1"/>
</nodes>
