<!-- expect: no floor -->
<robot name='urdf'><link name='a'/></robot>
