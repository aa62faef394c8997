<?xml version="1.0" encoding="UTF-8"?>
<!-- oval: 4 nodes where the 10 m straights meet the R=2.5 m semicircles (road centre line). -->
<nodes>
    <node id="SW" x="-5" y="-2.5" type="priority" radius="0"/>
    <node id="SE" x="5" y="-2.5" type="priority" radius="0"/>
    <node id="NE" x="5" y="2.5" type="priority" radius="0"/>
    <node id="NW" x="-5" y="2.5" type="priority" radius="0"/>
</nodes>
