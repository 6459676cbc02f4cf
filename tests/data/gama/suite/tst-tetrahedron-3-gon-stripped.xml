<?xml version="1.0"?>
<gama-local-adjustment xmlns="http://www.gnu.org/software/gama/gama-local-adjustment">

<description>
Tetrahedron with angular observations in gons
</description>

<network-general-parameters
   gama-local-version="2.03"
   gama-local-algorithm="envelope"
   gama-local-compiler="GNU C/C++ 12.2"
   axes-xy="ne"
   angles="left-handed"
/>

<network-processing-summary>

<coordinates-summary>
   <coordinates-summary-adjusted>    <count-xyz>2</count-xyz> <count-xy>0</count-xy> <count-z>2</count-z> </coordinates-summary-adjusted>
   <coordinates-summary-constrained> <count-xyz>1</count-xyz> <count-xy>0</count-xy> <count-z>1</count-z> </coordinates-summary-constrained>
   <coordinates-summary-fixed>       <count-xyz>0</count-xyz> <count-xy>2</count-xy> <count-z>0</count-z> </coordinates-summary-fixed>
</coordinates-summary>

<observations-summary>
   <distances>1</distances>
   <directions>15</directions>
   <angles>2</angles>
   <xyz-coords>0</xyz-coords>
   <h-diffs>0</h-diffs>
   <z-angles>15</z-angles>
   <s-dists>6</s-dists>
   <vectors>0</vectors>
   <azimuths>0</azimuths>
</observations-summary>

<project-equations>
   <equations>39</equations>
   <unknowns>12</unknowns>
   <degrees-of-freedom>28</degrees-of-freedom>
   <defect>1</defect>
   <sum-of-squares>6.2304730e+02</sum-of-squares>
   <connected-network/>
</project-equations>

<standard-deviation>
   <apriori>1.0000000e+01</apriori>
   <aposteriori>4.7171696e+00</aposteriori>
   <used>aposteriori</used>

   <probability>0.950</probability>
   <ratio>0.472</ratio>
   <lower>0.739</lower>
   <upper>1.260</upper>
   <failed/>

   <confidence-scale>2.0484071e+00</confidence-scale>
</standard-deviation>

</network-processing-summary>

<coordinates>

<fixed>
   <point> <id>1</id> <x>0.000000</x> <y>0.000000</y> </point>
   <point> <id>3</id> <x>1500.000000</x> <y>2598.076000</y> </point>
</fixed>

<approximate>
   <point> <id>1</id> <Z>0.000000</Z> </point>
   <point> <id>2</id> <X>3000.000000</X> <Y>0.000000</Y> <Z>0.000000</Z> </point>
   <point> <id>3</id> <z>0.134856</z> </point>
   <point> <id>4</id> <x>1500.022025</x> <y>865.911576</y> <z>2449.533882</z> </point>
</approximate>

<!-- capital X,Y,Z denote constrained coordinates -->
<adjusted>
   <point> <id>1</id> <Z>-0.0277376539983594</Z> </point>
   <point> <id>2</id> <X>3000.0057965952382801</X> <Y>0.0104877403095464</Y> <Z>0.0277376539983594</Z> </point>
   <point> <id>3</id> <z>0.1348560674184083</z> </point>
   <point> <id>4</id> <x>1500.0220249669503119</x> <y>865.9115762416663529</y> <z>2449.5338824149703214</z> </point>
</adjusted>

<orientation-shifts>
   <orientation> <id>1</id> <approx>0.000191</approx> <adj>0.000191</adj> </orientation>
   <orientation> <id>2</id> <approx>0.000239</approx> <adj>0.000239</adj> </orientation>
   <orientation> <id>3</id> <approx>0.000178</approx> <adj>0.000178</adj> </orientation>
   <orientation> <id>4</id> <approx>0.002157</approx> <adj>0.002157</adj> </orientation>
</orientation-shifts>

<!-- upper part of symmetric matrix band by rows -->
<cov-mat>
<dim>12</dim> <band>11</band>
<flt>6.1008351e+00</flt> <flt>-1.0619425e-01</flt> <flt>9.1932967e-01</flt>
<flt>-6.1008351e+00</flt> <flt>2.9774642e-01</flt> <flt>4.0347803e+00</flt>
<flt>3.0374958e-01</flt> <flt>2.7452627e-01</flt> <flt>-1.4988399e-01</flt>
<flt>-9.7301476e-02</flt> <flt>5.2030869e-01</flt> <flt>9.1046056e-02</flt>
<flt>2.3641780e+00</flt> <flt>9.3365498e-01</flt> <flt>1.0619425e-01</flt>
<flt>-7.1469961e-01</flt> <flt>6.9825149e-01</flt> <flt>4.8625302e-01</flt>
<flt>-5.6690927e-01</flt> <flt>7.4868369e-02</flt> <flt>3.9341294e-01</flt>
<flt>2.6339112e-01</flt> <flt>2.4389142e-01</flt> <flt>7.9717540e+00</flt>
<flt>-9.1932967e-01</flt> <flt>-1.2429360e+00</flt> <flt>5.8952860e-01</flt>
<flt>2.9071846e+00</flt> <flt>2.8182640e-01</flt> <flt>8.3625549e-01</flt>
<flt>1.4615105e+00</flt> <flt>4.1136509e-01</flt> <flt>9.0308322e-01</flt>
<flt>6.1008351e+00</flt> <flt>-2.9774642e-01</flt> <flt>-4.0347803e+00</flt>
<flt>-3.0374958e-01</flt> <flt>-2.7452627e-01</flt> <flt>1.4988399e-01</flt>
<flt>9.7301476e-02</flt> <flt>-5.2030869e-01</flt> <flt>-9.1046056e-02</flt>
<flt>1.9035164e+01</flt> <flt>-2.2001794e-01</flt> <flt>-7.4983798e+00</flt>
<flt>6.2833079e+00</flt> <flt>-8.7009214e-01</flt> <flt>4.5780819e-01</flt>
<flt>-1.1470746e-01</flt> <flt>-1.7566895e-01</flt> <flt>1.0631259e+01</flt>
<flt>6.4796147e-01</flt> <flt>-4.7478174e-02</flt> <flt>-5.4074520e-01</flt>
<flt>-5.0933263e-01</flt> <flt>1.3660556e+00</flt> <flt>1.0532783e-01</flt>
<flt>1.1026884e+01</flt> <flt>-2.2203295e+00</flt> <flt>1.3360085e+00</flt>
<flt>-5.3324633e-01</flt> <flt>2.1200651e-01</flt> <flt>3.3827037e-01</flt>
<flt>6.3310417e+00</flt> <flt>-2.1275469e-01</flt> <flt>2.2886262e-01</flt>
<flt>-3.0580578e-02</flt> <flt>-4.8217491e-03</flt> <flt>1.1986494e+00</flt>
<flt>7.7996578e-02</flt> <flt>-3.2081506e-02</flt> <flt>9.3322080e-02</flt>
<flt>2.3753569e+00</flt> <flt>1.3391445e-02</flt> <flt>1.7918135e-01</flt>
<flt>2.1272606e+00</flt> <flt>5.9784713e-02</flt> <flt>2.0399884e+00</flt>
</cov-mat>

<!-- original indexes from the adjustment -->
<original-index>
<ind>6</ind>
<ind>1</ind>
<ind>2</ind>
<ind>7</ind>
<ind>8</ind>
<ind>4</ind>
<ind>5</ind>
<ind>9</ind>
<ind>3</ind>
<ind>10</ind>
<ind>11</ind>
<ind>12</ind>
</original-index>

</coordinates>

<observations>

<angle> <from>1</from> <left>2</left> <right>3</right>
   <obs>66.6665519999999816</obs><adj>66.6664418673765766</adj> <stdev>0.5991503417510172</stdev>
   <qrr>0.144</qrr> <f>68.246</f> <std-residual>0.616</std-residual>
   <err-obs>-1.225</err-obs> <err-adj>-0.123</err-adj>
   </angle>
<angle> <from>1</from> <left>2</left> <right>3</right>
   <obs>66.6665519999999816</obs><adj>66.6664418673765766</adj> <stdev>0.5991503417510172</stdev>
   <qrr>0.144</qrr> <f>68.246</f> <std-residual>0.616</std-residual>
   <err-obs>-1.225</err-obs> <err-adj>-0.123</err-adj>
   </angle>
<direction> <from>1</from> <to>2</to>
   <obs>0.0000620000000000</obs> <adj>0.0000314846517716</adj> <stdev>1.0966825588759062</stdev>
   <qrr>0.206</qrr> <f>54.414</f> <std-residual>0.143</std-residual>
   <err-obs>-0.385</err-obs> <err-adj>-0.080</err-adj>
   </direction>
<direction> <from>1</from> <to>3</to>
   <obs>66.6666139999999956</obs> <adj>66.6664733520283903</adj> <stdev>1.0948284604965584</stdev>
   <qrr>0.206</qrr> <f>54.491</f> <std-residual>0.657</std-residual>
   <err-obs>-1.774</err-obs> <err-adj>-0.367</err-adj>
   </direction>
<direction> <from>1</from> <to>4</to>
   <obs>33.3289430000000024</obs> <adj>33.3291141633198436</adj> <stdev>1.2449540843724607</stdev>
   <qrr>0.190</qrr> <f>48.251</f> <std-residual>0.831</std-residual>
   <err-obs>2.338</err-obs> <err-adj>0.626</err-adj>
   </direction>
<direction> <from>1</from> <to>2</to>
   <obs>0.0000620000000000</obs> <adj>0.0000314846517716</adj> <stdev>1.0966825588759062</stdev>
   <qrr>0.206</qrr> <f>54.414</f> <std-residual>0.143</std-residual>
   <err-obs>-0.385</err-obs> <err-adj>-0.080</err-adj>
   </direction>
<direction> <from>1</from> <to>3</to>
   <obs>66.6666139999999956</obs> <adj>66.6664733520283903</adj> <stdev>1.0948284604965584</stdev>
   <qrr>0.206</qrr> <f>54.491</f> <std-residual>0.657</std-residual>
   <err-obs>-1.774</err-obs> <err-adj>-0.367</err-adj>
   </direction>
<direction> <from>1</from> <to>4</to>
   <obs>33.3289430000000024</obs> <adj>33.3291141633198436</adj> <stdev>1.2449540843724607</stdev>
   <qrr>0.190</qrr> <f>48.251</f> <std-residual>0.831</std-residual>
   <err-obs>2.338</err-obs> <err-adj>0.626</err-adj>
   </direction>
<slope-distance> <from>1</from> <to>2</to>
   <obs>3000.0050000000001091</obs> <adj>3000.0057965952382801</adj> <stdev>1.5375883721226062</stdev>
   <qrr>0.278</qrr> <f>47.426</f> <std-residual>0.320</std-residual>
   <err-obs>1.101</err-obs> <err-adj>0.304</err-adj>
   </slope-distance>
<slope-distance> <from>1</from> <to>3</to>
   <obs>2999.9870000000000800</obs> <adj>2999.9998212405516824</adj> <stdev>0.0002226850307229</stdev>
   <qrr>0.384</qrr> <f>99.992</f> <std-residual>4.384</std-residual>
   <err-obs>12.821</err-obs> <err-adj>0.000</err-adj>
   </slope-distance>
<slope-distance> <from>1</from> <to>4</to>
   <obs>3000.0369999999998072</obs> <adj>3000.0368436927137736</adj> <stdev>2.6763222889492986</stdev>
   <qrr>0.063</qrr> <f>8.491</f> <std-residual>0.133</std-residual>
   <err-obs>-0.961</err-obs> <err-adj>-0.805</err-adj>
   </slope-distance>
<distance> <from>1</from> <to>2</to>
   <obs>3000.0059999999998581</obs> <adj>3000.0057965952382801</adj> <stdev>1.5375883721226065</stdev>
   <qrr>0.054</qrr> <f>18.511</f> <std-residual>0.186</std-residual>
   <err-obs>-0.605</err-obs> <err-adj>-0.402</err-adj>
   </distance>
<zenith-angle> <from>1</from> <to>2</to>
   <obs>99.9988299999999981</obs><adj>99.9988227774016849</adj> <stdev>1.0482949784096978</stdev>
   <qrr>0.484</qrr> <f>69.558</f> <std-residual>0.022</std-residual>
   <err-obs>-0.080</err-obs> <err-adj>-0.007</err-adj>
   </zenith-angle>
<zenith-angle> <from>1</from> <to>3</to>
   <obs>99.9966079999999948</obs><adj>99.9965496538620471</adj> <stdev>1.0512370421195520</stdev>
   <qrr>0.483</qrr> <f>69.472</f> <std-residual>0.178</std-residual>
   <err-obs>-0.643</err-obs> <err-adj>-0.060</err-adj>
   </zenith-angle>
<zenith-angle> <from>1</from> <to>4</to>
   <obs>39.1810850000000030</obs><adj>39.1811190253836870</adj> <stdev>0.8491240828359335</stdev>
   <qrr>0.500</qrr> <f>75.341</f> <std-residual>0.102</std-residual>
   <err-obs>0.362</err-obs> <err-adj>0.022</err-adj>
   </zenith-angle>
<zenith-angle> <from>1</from> <to>2</to>
   <obs>99.9988299999999981</obs><adj>99.9988227774016849</adj> <stdev>1.0482949784096978</stdev>
   <qrr>0.484</qrr> <f>69.558</f> <std-residual>0.022</std-residual>
   <err-obs>-0.080</err-obs> <err-adj>-0.007</err-adj>
   </zenith-angle>
<zenith-angle> <from>1</from> <to>3</to>
   <obs>99.9966079999999948</obs><adj>99.9965496538620471</adj> <stdev>1.0512370421195520</stdev>
   <qrr>0.483</qrr> <f>69.472</f> <std-residual>0.178</std-residual>
   <err-obs>-0.643</err-obs> <err-adj>-0.060</err-adj>
   </zenith-angle>
<zenith-angle> <from>1</from> <to>4</to>
   <obs>39.1810850000000030</obs><adj>39.1811190253836870</adj> <stdev>0.8491240828359335</stdev>
   <qrr>0.500</qrr> <f>75.341</f> <std-residual>0.102</std-residual>
   <err-obs>0.362</err-obs> <err-adj>0.022</err-adj>
   </zenith-angle>
<direction> <from>2</from> <to>1</to>
   <obs>199.9997589999999832</obs> <adj>199.9999836882077489</adj> <stdev>1.4539785880917184</stdev>
   <qrr>0.165</qrr> <f>39.563</f> <std-residual>1.172</std-residual>
   <err-obs>3.540</err-obs> <err-adj>1.293</err-adj>
   </direction>
<direction> <from>2</from> <to>3</to>
   <obs>133.3334570000000099</obs> <adj>133.3333145133883306</adj> <stdev>1.4582929698492795</stdev>
   <qrr>0.165</qrr> <f>39.383</f> <std-residual>0.745</std-residual>
   <err-obs>-2.253</err-obs> <err-adj>-0.828</err-adj>
   </direction>
<direction> <from>2</from> <to>4</to>
   <obs>166.6701689999999587</obs> <adj>166.6700867984039007</adj> <stdev>1.6001558316801936</stdev>
   <qrr>0.145</qrr> <f>33.486</f> <std-residual>0.458</std-residual>
   <err-obs>-1.474</err-obs> <err-adj>-0.652</err-adj>
   </direction>
<slope-distance> <from>2</from> <to>3</to>
   <obs>2999.9920000000001892</obs> <adj>2999.9936343952749667</adj> <stdev>2.4002664797477546</stdev>
   <qrr>0.125</qrr> <f>17.930</f> <std-residual>0.978</std-residual>
   <err-obs>5.007</err-obs> <err-adj>3.372</err-adj>
   </slope-distance>
<slope-distance> <from>2</from> <to>4</to>
   <obs>2999.9699999999997999</obs> <adj>2999.9693936844823838</adj> <stdev>2.6891605540900074</stdev>
   <qrr>0.059</qrr> <f>8.052</f> <std-residual>0.527</std-residual>
   <err-obs>-3.923</err-obs> <err-adj>-3.317</err-adj>
   </slope-distance>
<zenith-angle> <from>2</from> <to>1</to>
   <obs>100.0011669999999810</obs><adj>100.0011772225983009</adj> <stdev>1.0482949784096978</stdev>
   <qrr>0.484</qrr> <f>69.558</f> <std-residual>0.031</std-residual>
   <err-obs>0.113</err-obs> <err-adj>0.010</err-adj>
   </zenith-angle>
<zenith-angle> <from>2</from> <to>3</to>
   <obs>99.9978110000000129</obs><adj>99.9977268706304585</adj> <stdev>1.0764440944369382</stdev>
   <qrr>0.481</qrr> <f>68.740</f> <std-residual>0.257</std-residual>
   <err-obs>-0.932</err-obs> <err-adj>-0.091</err-adj>
   </zenith-angle>
<zenith-angle> <from>2</from> <to>4</to>
   <obs>39.1810279999999977</obs><adj>39.1811337894045195</adj> <stdev>0.8828047586557553</stdev>
   <qrr>0.498</qrr> <f>74.363</f> <std-residual>0.318</std-residual>
   <err-obs>1.132</err-obs> <err-adj>0.074</err-adj>
   </zenith-angle>
<direction> <from>3</from> <to>1</to>
   <obs>266.6665429999999901</obs> <adj>266.6664866620176895</adj> <stdev>1.4585131629848727</stdev>
   <qrr>0.165</qrr> <f>39.374</f> <std-residual>0.294</std-residual>
   <err-obs>-0.891</err-obs> <err-adj>-0.327</err-adj>
   </direction>
<direction> <from>3</from> <to>2</to>
   <obs>333.3334879999999885</obs> <adj>333.3333756198217657</adj> <stdev>1.4660012830413691</stdev>
   <qrr>0.164</qrr> <f>39.063</f> <std-residual>0.589</std-residual>
   <err-obs>-1.788</err-obs> <err-adj>-0.664</err-adj>
   </direction>
<direction> <from>3</from> <to>4</to>
   <obs>300.0004629999999679</obs> <adj>300.0006317181604913</adj> <stdev>1.5997414945863597</stdev>
   <qrr>0.145</qrr> <f>33.504</f> <std-residual>0.939</std-residual>
   <err-obs>3.025</err-obs> <err-adj>1.337</err-adj>
   </direction>
<slope-distance> <from>3</from> <to>4</to>
   <obs>2999.9899999999997817</obs> <adj>2999.9915302699560016</adj> <stdev>2.6892824789586114</stdev>
   <qrr>0.059</qrr> <f>8.048</f> <std-residual>1.331</std-residual>
   <err-obs>9.906</err-obs> <err-adj>8.376</err-adj>
   </slope-distance>
<zenith-angle> <from>3</from> <to>1</to>
   <obs>100.0033880000000011</obs><adj>100.0034503461379529</adj> <stdev>1.0512370421195520</stdev>
   <qrr>0.483</qrr> <f>69.472</f> <std-residual>0.190</std-residual>
   <err-obs>0.688</err-obs> <err-adj>0.064</err-adj>
   </zenith-angle>
<zenith-angle> <from>3</from> <to>2</to>
   <obs>100.0020619999999809</obs><adj>100.0022731293695273</adj> <stdev>1.0764440944369382</stdev>
   <qrr>0.481</qrr> <f>68.740</f> <std-residual>0.645</std-residual>
   <err-obs>2.340</err-obs> <err-adj>0.229</err-adj>
   </zenith-angle>
<zenith-angle> <from>3</from> <to>4</to>
   <obs>39.1852370000000008</obs><adj>39.1857352313335170</adj> <stdev>0.8644472326298596</stdev>
   <qrr>0.499</qrr> <f>74.897</f> <std-residual>1.495</std-residual>
   <err-obs>5.317</err-obs> <err-adj>0.335</err-adj>
   </zenith-angle>
<direction> <from>4</from> <to>1</to>
   <obs>233.3271259999999927</obs> <adj>233.3271484412068162</adj> <stdev>1.8066298966953667</stdev>
   <qrr>0.113</qrr> <f>24.904</f> <std-residual>0.141</std-residual>
   <err-obs>0.515</err-obs> <err-adj>0.290</err-adj>
   </direction>
<direction> <from>4</from> <to>2</to>
   <obs>366.6680979999999863</obs> <adj>366.6681688727349524</adj> <stdev>1.8483484757825488</stdev>
   <qrr>0.107</qrr> <f>23.170</f> <std-residual>0.460</std-residual>
   <err-obs>1.730</err-obs> <err-adj>1.021</err-adj>
   </direction>
<direction> <from>4</from> <to>3</to>
   <obs>99.9987459999999970</obs> <adj>99.9986526860582217</adj> <stdev>1.8435308916231539</stdev>
   <qrr>0.107</qrr> <f>23.370</f> <std-residual>0.604</std-residual>
   <err-obs>-2.261</err-obs> <err-adj>-1.327</err-adj>
   </direction>
<zenith-angle> <from>4</from> <to>1</to>
   <obs>160.8190219999999897</obs><adj>160.8188809746163201</adj> <stdev>0.8491240828359335</stdev>
   <qrr>0.500</qrr> <f>75.341</f> <std-residual>0.423</std-residual>
   <err-obs>-1.502</err-obs> <err-adj>-0.091</err-adj>
   </zenith-angle>
<zenith-angle> <from>4</from> <to>2</to>
   <obs>160.8186689999999999</obs><adj>160.8188662105954734</adj> <stdev>0.8828047586557553</stdev>
   <qrr>0.498</qrr> <f>74.363</f> <std-residual>0.592</std-residual>
   <err-obs>2.111</err-obs> <err-adj>0.139</err-adj>
   </zenith-angle>
<zenith-angle> <from>4</from> <to>3</to>
   <obs>160.8143579999999986</obs><adj>160.8142647686664759</adj> <stdev>0.8644472326298596</stdev>
   <qrr>0.499</qrr> <f>74.897</f> <std-residual>0.280</std-residual>
   <err-obs>-0.995</err-obs> <err-adj>-0.063</err-adj>
   </zenith-angle>

</observations>

</gama-local-adjustment>
