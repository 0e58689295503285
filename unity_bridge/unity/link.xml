<!--
  IL2CPP managed code stripping (Android standalone headsets; any IL2CPP build): keep what is only
  reached by reflection. Newtonsoft.Json builds the message classes of Comanip.Headset.Protocol by
  reflection (their property setters look unused to the linker); NetMQ, AsyncIO and NaCl create
  some of their types by reflection too. Unity reads link.xml files from the project's Assets
  folder: copy this file to Assets/ (docs/unity.md, "Build targets"). Not yet tried on a device.
-->
<linker>
  <assembly fullname="Comanip.Headset.Protocol" preserve="all"/>
  <assembly fullname="Comanip.Headset.Runtime" preserve="all"/>
  <assembly fullname="Newtonsoft.Json" preserve="all"/>
  <assembly fullname="NetMQ" preserve="all"/>
  <assembly fullname="AsyncIO" preserve="all"/>
  <assembly fullname="NaCl" preserve="all"/>
</linker>
