<?xml version="1.0" encoding="UTF-8"?>
<!-- highway: a full-scale ring, 4 nodes where the 400 m straights meet the R=150 m semicircles (road centre line). -->
<nodes>
    <node id="SW" x="-200" y="-150" type="priority" radius="0"/>
    <node id="SE" x="200" y="-150" type="priority" radius="0"/>
    <node id="NE" x="200" y="150" type="priority" radius="0"/>
    <node id="NW" x="-200" y="150" type="priority" radius="0"/>
</nodes>
